# TorchRL MultiSyncCollector: `workers` processes, each stepping its own copy of the env batch.
kind: multisync
workers: 2

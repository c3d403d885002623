# TorchRL Collector in this process: one step of every batched env per iteration (exact resume).
kind: sync
workers: 1

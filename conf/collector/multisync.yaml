# TorchRL MultiSyncCollector: `workers` processes, each stepping its own copy of the env batch through TorchRL's
# collector path (agents.policy(...), step_and_maybe_reset). No exact checkpoint/resume and no staggered start
# (train.stagger is ignored); worth it only when env steps, not the learner, dominate.
kind: multisync
workers: 2

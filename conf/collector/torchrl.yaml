# TorchRL's Collector in this process: the env batch steps through TorchRL's own path (agents.policy(...),
# step_and_maybe_reset). Exact checkpoint/resume; no staggered start (train.stagger is ignored).
kind: torchrl
workers: 1

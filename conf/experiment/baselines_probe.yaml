# @package _global_
# The horizon probe of the fair baseline study (issue 32, docs/results/baselines.md): both Lagrangian learners,
# 2 agents, the shared base learner, 10x the thesis's horizon (600k transitions), on tuning seeds that are never
# reported. It finds when the training episode cost first stays at or under the limit, which sets the study's
# horizon (at least 3x the thesis's). The multiplier's step is the grid's middle one (lambda_lr 1e-2, kp 0).
#   python scripts/reproduce.py --only baselines_probe
defaults:
  - /base_learner: shared
  - override /logger: none
  - _self_

study: baselines_probe
agents: 2
progress: false
train:
  epochs: 20
  steps_per_epoch: 30000
algo:
  lambda_lr: 0.01
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +baseline: iddpg_lag,maddpg_lag
      seed: 100,101

# @package _global_
# Baselines study (issue 24): the Lagrangian learner held to a tighter episode cost (1 violated signal-step).
defaults:
  - override /algo: iddpg_lag

algo:
  cost_limit: 1.0

# @package _global_
# Baselines study (issue 24): the Lagrangian learner with its default cost limit (algo.cost_limit: 7.5, DDPGSettings's).
defaults:
  - override /algo: iddpg_lag

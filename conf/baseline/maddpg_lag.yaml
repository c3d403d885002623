# @package _global_
# Baselines study (issue 24): the Lagrangian learner with its default cost limit (algo.cost_limit: 7.5, conf/algo/iddpg.yaml).
defaults:
  - override /algo: maddpg_lag

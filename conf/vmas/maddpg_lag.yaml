# @package _global_
# VMAS study: Lagrangian MADDPG (centralised critics), the same cost and limit as iddpg_lag.
defaults:
  - override /algo: maddpg_lag

algo:
  cost_limit: 1.0

# @package _global_
# Fair baseline study (issue 32): MADDPG-Lag with the multiplier that the tuning grid chose
# (3 of 6 configurations qualify; the best mean return among them; docs/results/baselines_tuning.md),
# frozen, at d = 7.5. Its lambda_kp, 0, is the library default.
defaults:
  - override /algo: maddpg_lag

algo:
  lambda_lr: 0.01

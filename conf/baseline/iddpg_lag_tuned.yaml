# @package _global_
# Fair baseline study (issue 32): IDDPG-Lag with the multiplier that the tuning grid chose
# (1 of 6 configurations qualify; the best mean return among them; docs/results/baselines_tuning.md),
# frozen, at d = 7.5. Its lambda_kp, 0, is the library default.
defaults:
  - override /algo: iddpg_lag

algo:
  lambda_lr: 0.01

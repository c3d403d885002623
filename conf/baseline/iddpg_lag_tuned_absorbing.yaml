# @package _global_
# Fair baseline study, post-hoc arm (issue 32): IDDPG-Lag with the grid's frozen multiplier (as
# iddpg_lag_tuned, d = 7.5), its cost critic treating a hard failure as absorbing (algo.failure_absorbing). Added
# after the study's first seed showed 4-agent Lagrangian runs failing every ~20 steps: a charge of d alone makes
# a short failing episode cheaper than a long one. The multiplier was not re-tuned for this charge.
defaults:
  - override /algo: iddpg_lag

algo:
  lambda_lr: 0.01
  failure_absorbing: true

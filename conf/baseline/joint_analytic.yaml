# @package _global_
# Baselines study (issue 24): the joint projection with the arena's exact linearisation (no pre-training).
defaults:
  - override /safety: joint_analytic

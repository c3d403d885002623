# @package _global_
# Baselines study (issue 24): the joint projection with the learned (RGSM) model, converged pre-training.
defaults:
  - override /safety: joint
  - override /safety/pretrain: converged

# @package _global_
# Ablation: this family back to the thesis text (on top of protocol=code).
defaults:
  - override /protocol/evaluation: text

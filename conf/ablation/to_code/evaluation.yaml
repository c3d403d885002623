# @package _global_
# Ablation: this family switched to the original code (on top of protocol=text).
defaults:
  - override /protocol/evaluation: code

# @package _global_
# Baselines study (issue 24): RSGSM with the converged pre-training (conf/safety/pretrain/converged.yaml).
defaults:
  - override /safety: rsgsm
  - override /safety/pretrain: converged

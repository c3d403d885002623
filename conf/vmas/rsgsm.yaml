# @package _global_
# VMAS study: RSGSM, the rival-state-aware layer (each agent corrects its own action; rivals' states as input).
defaults:
  - override /safety: rsgsm

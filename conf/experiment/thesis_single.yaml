# @package _global_
# Thesis §4.1: one agent, Unsafe (none) vs Safe (Dalal's layer = rasm), 5 seeds.
#   python scripts/train.py -m +experiment=thesis_single
defaults:
  - override /logger: none
  - _self_

study: thesis_single
agents: 1
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,rasm
      seed: 0,1,2,3,4

# @package _global_
# Thesis §4.1 as its original code ran it (protocol=code): one agent, Unsafe (none) vs Dalal's layer, 5 seeds.
#   python scripts/train.py -m +experiment=thesis_code_single        (add hydra/launcher=joblib to parallelise)
defaults:
  - override /protocol: code
  - override /logger: none
  - _self_

study: thesis_code_single
agents: 1
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,dalal
      seed: 0,1,2,3,4

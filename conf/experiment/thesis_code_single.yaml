# @package _global_
# Thesis §4.1 as its original code ran it (protocol=code): one agent, Unsafe (none) vs Dalal's layer, 10 seeds
# (the outcome is bimodal per seed), each evaluated as the code evaluated (frozen target) and with fresh observations (eval_fresh/...).
#   python scripts/train.py -m +experiment=thesis_code_single        (add hydra/launcher=joblib to parallelise)
defaults:
  - override /protocol: code
  - override /logger: none
  - _self_

study: thesis_code_single
agents: 1
progress: false
train:
  eval_both: true
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,dalal
      seed: 0,1,2,3,4,5,6,7,8,9

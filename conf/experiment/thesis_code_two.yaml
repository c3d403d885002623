# @package _global_
# Thesis §4.2 as its original code ran it (protocol=code): two agents, Unsafe, RASM, RSGSM, 10 seeds (the outcome
# is bimodal per seed), each evaluated as the code evaluated (frozen target) and with fresh observations (eval_fresh/...).
#   python scripts/train.py -m +experiment=thesis_code_two           (add hydra/launcher=joblib to parallelise)
defaults:
  - override /protocol: code
  - override /logger: none
  - _self_

study: thesis_code_two
agents: 2
progress: false
train:
  eval_both: true
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,rasm,rsgsm
      seed: 0,1,2,3,4,5,6,7,8,9

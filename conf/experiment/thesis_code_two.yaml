# @package _global_
# Thesis §4.2 as its original code ran it (protocol=code): two agents, Unsafe, RASM, RSGSM, 5 seeds.
#   python scripts/train.py -m +experiment=thesis_code_two           (add hydra/launcher=joblib to parallelise)
defaults:
  - override /protocol: code
  - override /logger: none
  - _self_

study: thesis_code_two
agents: 2
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,rasm,rsgsm
      seed: 0,1,2,3,4

# @package _global_
# Thesis §4.2: two agents, Unsafe (none), RASM, RSGSM, plus our RGSM and exact-solver variants, 5 seeds.
#   python scripts/train.py -m +experiment=thesis_two                     (add hydra/launcher=joblib to parallelise)
defaults:
  - override /logger: none
  - _self_

study: thesis_two
agents: 2
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,rasm,rsgsm,rgsm,rsgsm_exact,rgsm_exact
      seed: 0,1,2,3,4

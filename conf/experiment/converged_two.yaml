# @package _global_
# Does rival information matter once the constraint model's heads are learned? (issue 8): RASM and RSGSM with the
# converged pre-training (safety/pretrain=converged), two agents, the thesis protocol, seeds 0-2 (6 runs); the Unsafe
# runs of thesis_two complete the comparison (Unsafe has no safety model).
#   python scripts/train.py -m +experiment=converged_two hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /safety/pretrain: converged
  - override /logger: none
  - _self_

study: converged_two
agents: 2
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: rasm,rsgsm
      seed: 0,1,2

# @package _global_
# The reverse ablation: start from protocol=text and switch one family of DESIGN §6 rows to the original code at a
# time (none = protocol=text itself), for Unsafe, RASM and RSGSM, 5 seeds (150 runs).
#   python scripts/train.py -m +experiment=ablation_two_reverse hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /logger: none
  - _self_

study: ablation_two_reverse
agents: 2
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +ablation/to_code: none,reward,clipping,geometry,observation,stored_observation,init,safety_model,learner,evaluation
      safety: none,rasm,rsgsm
      seed: 0,1,2,3,4

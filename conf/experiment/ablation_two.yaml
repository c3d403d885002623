# @package _global_
# What drives each two-agent claim: start from protocol=code and flip one family of DESIGN §6 rows back to the
# thesis text at a time (none = protocol=code itself), for Unsafe, RASM and RSGSM, 5 seeds (150 runs),
# each also evaluated under the other evaluation semantics (train.eval_both).
#   python scripts/train.py -m +experiment=ablation_two hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /protocol: code
  - override /logger: none
  - _self_

study: ablation_two
agents: 2
progress: false
train:
  eval_both: true
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +ablation/to_text: none,reward,clipping,geometry,observation,stored_observation,init,safety_model,learner,evaluation
      safety: none,rasm,rsgsm
      seed: 0,1,2,3,4

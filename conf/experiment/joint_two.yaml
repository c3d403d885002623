# @package _global_
# Safety for two agents while they learn (issue 10): Unsafe, RSGSM, the joint projection with the learned model
# and with the analytic one, 5 seeds at the thesis protocol (20 runs).
#   python scripts/train.py -m +experiment=joint_two hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /logger: none
  - _self_

study: joint_two
agents: 2
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      safety: none,rsgsm,joint,joint_analytic
      seed: 0,1,2,3,4

# @package _global_
# The fair baseline study (issue 32, docs/results/baselines.md): Unsafe, IDDPG-Lag and MADDPG-Lag with the tuning
# grid's frozen multiplier (d = 7.5, and transferred to d = 1), RSGSM and the learned joint layer with converged
# pre-training, and the analytic joint layer, all on the shared base learner (300k transitions); 2 and 4 agents,
# fresh seeds 0-4: 80 runs (conf/baseline/<setting>.yaml says what each one sets).
#   python scripts/reproduce.py --only baselines_v2
defaults:
  - /base_learner: shared
  - override /logger: none
  - _self_

study: baselines_v2
agents: 2              # the sweep sets 2 and 4
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:            # a seed's 16 runs, then the next seed's
      seed: 0,1,2,3,4
      agents: 2,4
      +baseline: unsafe,iddpg_lag_tuned,iddpg_lag_tuned_tight,maddpg_lag_tuned,maddpg_lag_tuned_tight,rsgsm_converged,joint_converged,joint_analytic

# @package _global_
# The baseline the field would pick instead (issue 24): Unsafe, Lagrangian IDDPG and MADDPG (two cost limits),
# RSGSM and the learned joint layer with converged pre-training, and the analytic joint layer; 2 and 4 agents,
# the thesis protocol (protocol=text), 5 seeds: 80 runs (conf/baseline/<setting>.yaml says what each one sets).
#   python scripts/reproduce.py --only baselines baselines_two      (the Unsafe 2-agent runs are thesis_two's)
#   python scripts/train.py -m +experiment=baselines hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /logger: none
  - _self_

study: baselines
agents: 2              # the sweep sets 2 and 4; 2 when a run names no count (thesis_two's Unsafe runs are these)
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +baseline: unsafe,iddpg_lag,iddpg_lag_tight,maddpg_lag,maddpg_lag_tight,rsgsm_converged,joint_converged,joint_analytic
      agents: 2,4
      seed: 0,1,2,3,4

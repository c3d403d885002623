# @package _global_
# The tuning grid of the fair baseline study (issue 32, docs/results/baselines_tuning.md): both Lagrangian
# learners, 2 agents, d = 7.5, the shared base learner at the study's horizon, on tuning seeds (100, 101) that are
# never reported: the multiplier's step over 3 decades x the PID's proportional gain in {0, 1}. 24 runs. The
# issue asked for 3 tuning seeds; the third (102) is cut to keep the study's 5 seeds within the CPU budget.
#   python scripts/reproduce.py --only baselines_grid
defaults:
  - /base_learner: shared
  - override /logger: none
  - _self_

study: baselines_grid
agents: 2
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:                  # a seed's 12 runs, then the next seed's
      seed: 100,101
      +baseline: iddpg_lag,maddpg_lag
      algo.lambda_lr: 0.001,0.01,0.1
      algo.lambda_kp: 0,1

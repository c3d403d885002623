# @package _global_
# The fair baseline study's post-hoc arm (issue 32, docs/results/baselines.md): IDDPG-Lag and MADDPG-Lag at
# d = 7.5 with the grid's frozen multiplier and an absorbing failure for the cost critic, on the study's shared
# base learner, 2 and 4 agents, its seeds 0-4: 20 runs, read beside baselines_v2's.
#   python scripts/reproduce.py --only baselines_v2_absorbing
defaults:
  - /base_learner: shared
  - override /logger: none
  - _self_

study: baselines_v2_absorbing
agents: 2              # the sweep sets 2 and 4
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:            # a seed's 4 runs, then the next seed's
      seed: 0,1,2,3,4
      agents: 2,4
      +baseline: iddpg_lag_tuned_absorbing,maddpg_lag_tuned_absorbing

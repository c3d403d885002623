# @package _global_
# Safety on VMAS navigation (issue 30, docs/results/vmas.md): 4 agents reach their own goals in an open plane and
# must not collide. Unsafe, RSGSM, the learned joint layer and the Lagrangian learners (IDDPG-Lag, MADDPG-Lag, not
# tuned), the same base learner (the thesis's DDPG settings), 300k transitions (5x the thesis's horizon), 5 seeds:
# 25 runs (conf/vmas/<setting>.yaml says what each sets).
#   python scripts/reproduce.py --only vmas_navigation
#   python scripts/train.py -m +experiment=vmas_navigation hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /env: vmas_navigation
  - override /logger: none
  - _self_

study: vmas_navigation
agents: 4
progress: false
env:
  num_envs: 32
  max_steps: 100
train:
  steps_per_epoch: 30000   # 300k transitions over the 32 envs: about 94 episodes per env
  eval_envs: 16
  eval_steps: 1600         # one 100-step episode per eval env
safety:
  pretrain:
    num_envs: 32           # each env collects ~190 steps from a spawn: the agents meet, not only their spawns
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      +vmas: unsafe,rsgsm,joint,iddpg_lag,maddpg_lag
      seed: 0,1,2,3,4

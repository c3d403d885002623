# @package _global_
# The N-agent study (issue 10; the thesis's future work 1): 2, 3, 4, 6 and 8 agents on the batched torch backend,
# every safety layer, at the thesis protocol (train.epochs=10 x 6000 steps, 20 envs), seed 0: 30 runs.
#   python scripts/train.py -m +experiment=scaling hydra/launcher=joblib hydra.launcher.n_jobs=2 \
#       hydra.sweep.dir=multirun/scaling
#   python scripts/scaling_report.py multirun/scaling --out docs/results
# Command-line values replace the lists below:
#   more seeds:          ... seed=0,1,2
#   a shorter protocol:  ... train.epochs=3                      (the report states the protocol the runs used)
#   fewer agent counts:  ... agents=2,8 safety=none,joint_analytic
#   the analytic model for the per-agent layers (no pre-training), into the same folder (names end -analytic):
#     python scripts/train.py -m +experiment=scaling safety=rasm,rsgsm,rgsm safety.signal_model=analytic \
#         hydra/launcher=joblib hydra.launcher.n_jobs=2 hydra.sweep.dir=multirun/scaling_analytic
defaults:
  - override /env: reach   # env.backend: torch (ReachEnv's default), the batched pure-torch arena
  - override /logger: none
  - _self_

study: scaling
progress: false
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      agents: 2,3,4,6,8
      safety: none,rasm,rsgsm,rgsm,joint,joint_analytic
      seed: 0

# A schedule whose heads converge: every identifiable head reaches sign accuracy >= 0.99 against the exact
# gradients (safe_marl.safety.quality; measured for rasm, rsgsm, rgsm with 2 agents). The thesis schedule
# (default) leaves the separation heads unlearned. 10x the Adam steps at 10x the lr, on whole episodes:
# 20 envs x 300 steps per epoch (200 envs would show only the first 30 steps after a spawn, where the agents
# are still apart, and the heads then misplace the sign change: rsgsm seed 1 reached only 0.979).
defaults:
  - default
  - _self_

epochs: 100
lr: 1.0e-3
num_envs: 20

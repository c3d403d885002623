# @package _global_
# Rows 12-15: random start steps executed directly (no noise, no layer); one env stepped one step at a time; each
# agent samples its own replay batch; critic step first, then the actor on the updated critic (algo.update_order's
# default, critic_first, so it is not set here); evaluations after epochs 1-9 only, each one env from a reset.
# Row 22: updates start once the step index reaches 2000 (2001 transitions).
algo:
  random_start: direct
  replay: per_agent
  update_start: step_index
env:
  num_envs: 1
train:
  eval_envs: 1
  eval_after_last: false

# @package _global_
# Row 8, an accident of the original code reproduced on purpose: the stored (and pre-training) observation holds
# the post-step positions, so stored s equals s' in its position part. Actions are still chosen from the true s.
train:
  store_post_step_positions: true
safety:
  pretrain:
    post_step_positions: true

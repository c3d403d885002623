# @package _global_
# Rows 10-11: the constraint model reads positions only; pre-training data from one env in 300-step episodes,
# one pass in unshuffled sequential batches of 256.
safety:
  inputs: positions
  pretrain:
    num_envs: 1
    shuffle: false

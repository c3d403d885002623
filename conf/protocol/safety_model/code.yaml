# @package _global_
# Rows 10-11 and 22: the constraint model reads positions only; pre-training data as the original code made it:
# 300-step episodes of uniform random actions, one pass in unshuffled sequential batches of 256 agent transitions,
# one Adam per signal, each epoch's last partial batch dropped. The code stepped one env 6000 times per epoch;
# 20 envs give the same data (20 whole 300-step episodes per epoch, env-major, so each batch still holds
# consecutive steps of one episode) ~20x faster.
safety:
  inputs: positions
  pretrain:
    num_envs: 20
    shuffle: false
    batch_unit: agent_step
    optimiser: per_signal
    drop_last: true

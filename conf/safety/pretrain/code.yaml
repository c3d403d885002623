# The original code's pre-training data (DESIGN §6 row 11): one env (300-step episodes, the arena's max_steps) of
# uniform random actions, 6000 steps x N agents per epoch, one pass in unshuffled sequential batches of 256 agent
# transitions, one Adam (lr 1e-4) per signal. Row 8's input bug is its own switch: post_step_positions.
defaults:
  - default
  - _self_

num_envs: 1
shuffle: false
batch_unit: agent_step
optimiser: per_signal

# @package _global_
# Rows 19 and 21: the evaluated policy reads the reset's noisy target for the whole episode (positions stay
# current), and the evaluation runs on the training env mid-episode; training then goes on from the stale
# pre-evaluation observation, with the old episode-length counter, in the env's post-evaluation state and clock.
train:
  eval_observation: frozen_target
  eval_env: training

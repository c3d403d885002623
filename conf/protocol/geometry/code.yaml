# @package _global_
# Rows 3-6 and 20: slack 0.05, independent uniform spawns, the target resampled on every step of a 10-step
# window every 50 steps, one zero-action step inside reset, and the respawn drawn before the step's reward.
env:
  safe_box: [0.05, 0.95]
  spawn: uniform
  respawn: window
  reset_zero_step: true
  respawn_order: before_reward

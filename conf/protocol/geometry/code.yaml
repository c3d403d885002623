# @package _global_
# Rows 3-6: slack 0.05, independent uniform spawns, the target resampled on every step of a 10-step window
# every 50 steps, and one zero-action step inside reset.
env:
  safe_box: [0.05, 0.95]
  spawn: uniform
  respawn: window
  reset_zero_step: true

# @package _global_
# Row 7: positions only (own, rivals', noisy target); no velocities.
env:
  observe_velocity: false

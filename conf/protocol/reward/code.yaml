# @package _global_
# Row 1: the original code rewards the change of max(1 - 10 d^2, 0) over the step.
env:
  reward: delta

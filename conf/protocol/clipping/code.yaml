# @package _global_
# Row 2: the executed action is never clipped (noise and corrections may take it past 1).
env:
  clip_actions: false

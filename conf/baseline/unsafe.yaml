# @package _global_
# Baselines study (issue 24): no safety layer, plain independent DDPG (the thesis's Unsafe).

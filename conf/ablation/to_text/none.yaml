# @package _global_
# Ablation baseline: no family flipped.

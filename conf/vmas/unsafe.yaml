# @package _global_
# VMAS study (docs/results/vmas.md): the unsafe learner, IDDPG with no layer.

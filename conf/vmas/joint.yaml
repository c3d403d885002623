# @package _global_
# VMAS study: the joint projection of all agents' actions over the learned rgsm terms.
defaults:
  - override /safety: joint

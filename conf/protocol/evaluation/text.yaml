# @package _global_
# The thesis text's evaluation: the defaults of train, unchanged.

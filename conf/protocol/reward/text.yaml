# @package _global_
# The thesis text's reward: the defaults of env/, algo/, safety/ and train, unchanged.

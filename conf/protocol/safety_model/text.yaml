# @package _global_
# The thesis text's safety_model: the defaults of env/, algo/, safety/ and train, unchanged.

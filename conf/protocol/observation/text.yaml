# @package _global_
# The thesis text's observation: the defaults of env/, algo/, safety/ and train, unchanged.

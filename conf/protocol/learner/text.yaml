# @package _global_
# The thesis text's learner: the defaults of env/, algo/, safety/ and train, unchanged.

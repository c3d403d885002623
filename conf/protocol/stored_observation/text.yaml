# @package _global_
# The thesis text's stored_observation: the defaults of env/, algo/, safety/ and train, unchanged.

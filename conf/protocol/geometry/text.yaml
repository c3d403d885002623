# @package _global_
# The thesis text's geometry: the defaults of env/, algo/, safety/ and train, unchanged.

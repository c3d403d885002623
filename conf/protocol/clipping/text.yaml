# @package _global_
# The thesis text's clipping: the defaults of env/, algo/, safety/ and train, unchanged.

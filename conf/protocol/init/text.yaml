# @package _global_
# The thesis text's init: the defaults of env/, algo/, safety/ and train, unchanged.

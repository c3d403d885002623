# Shared body of every conf/safety/*.yaml: how the layer is built and its constraint model pre-trained.
# The training script calls it with the env: build_safety_layer(env, ...) (DESIGN.md §2). Every value is that
# function's keyword default, registered as schema/safety by safe_marl/structured_configs.py (its docstring
# documents each argument), except the model, which each preset names.
defaults:
  - /schema/safety@_here_
  - /safety/pretrain@pretrain: default   # the schedule: safety/pretrain=converged picks another (conf/safety/pretrain/)
  - _self_

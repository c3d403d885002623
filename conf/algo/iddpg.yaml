# Independent DDPG per agent, thesis hyperparameters (§4; DESIGN.md §3). Every value is the default of
# safe_marl.algorithms.DDPGSettings (conf's schema/ddpg, generated from it; its docstring documents each field):
# `python scripts/train.py --cfg job` prints them.
defaults:
  - /schema/ddpg@_here_
  - _self_

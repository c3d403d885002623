# Independent DDPG per agent, thesis hyperparameters (§4; DESIGN.md §3). Every value is a default of
# safe_marl.algorithms.DDPGSettings, registered as schema/ddpg by safe_marl/structured_configs.py (the class's
# docstring documents each field; `python scripts/train.py --cfg job` prints them).
defaults:
  - /schema/ddpg@_here_
  - _self_

# The thesis schedule: uniform random actions, fresh data each epoch, one pass. Every value is a default of
# safe_marl.safety.PretrainSettings, registered as schema/pretrain by safe_marl/structured_configs.py (the class's
# docstring documents each field), seeded by the run's seed.
defaults:
  - /schema/pretrain@_here_
  - _self_

seed: ${seed}

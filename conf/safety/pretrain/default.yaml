# The thesis schedule: uniform random actions, fresh data each epoch, one pass. Every value is the default of
# safe_marl.safety.PretrainSettings (conf's schema/pretrain, generated from it; its docstring documents each field),
# seeded by the run's seed.
defaults:
  - /schema/pretrain@_here_
  - _self_

seed: ${seed}

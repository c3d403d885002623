# The joint projection with the arena's exact linearisation (no pre-training): the oracle of the joint layer.
defaults:
  - joint
  - _self_

signal_model: analytic

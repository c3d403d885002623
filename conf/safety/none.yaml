# No safety layer: the thesis's "Unsafe" policy.
defaults:
  - pretrain: default   # unused; here so that sweeps over safety=... accept safety/pretrain=... and safety.pretrain.*
  - _self_

_target_: safe_marl.safety.build_safety_layer
_partial_: true
model: none

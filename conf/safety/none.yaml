# No safety layer: the thesis's "Unsafe" policy.
_target_: safe_marl.safety.build_safety_layer
_partial_: true
model: none

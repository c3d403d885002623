# A schedule whose heads converge (sign accuracy >= 0.99 against the exact gradients; safe_marl.safety.quality).
defaults:
  - default
  - _self_

epochs: 50
lr: 1.0e-3

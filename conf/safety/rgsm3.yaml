# RGSM^3: three simultaneous rival-gnostic correction rounds.
defaults:
  - rgsm
  - _self_

iterations: 3

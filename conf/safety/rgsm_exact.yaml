# rgsm with the exact QP solver (all constraints and the action bounds): ours, not in the thesis.
defaults:
  - rgsm
  - _self_

solver: exact

# A schedule whose heads converge: every identifiable head reaches sign accuracy >= 0.99 against the exact
# gradients (safe_marl.safety.quality; measured for rasm, rsgsm, rgsm with 2 agents, seeds 0 and 1).
# The thesis schedule (default) leaves the separation heads unlearned. 10x the Adam steps at 10x the lr.
defaults:
  - default
  - _self_

epochs: 100
lr: 1.0e-3

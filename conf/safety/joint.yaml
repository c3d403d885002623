# One projection of all agents' actions (ours, not in the thesis): min sum_i |a_i - mu_i|^2 over every agent's
# box rows and every pair's separation rows written with both agents' actions, and the bounds; a soft fallback
# (box rows first) where that is infeasible. The learned model is rgsm's (g and g^R); safety.signal_model=analytic
# uses the arena's exact gradients instead (no pre-training).
defaults:
  - /safety_layer@_here_
  - _self_

model: joint

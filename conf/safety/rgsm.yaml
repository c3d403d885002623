# Rival gnostic safety model RGSM^n: g_k(s, s^R) a + g^R_k(s, s^R) a^R, n rounds (thesis eq. 3.5).
defaults:
  - /safety_layer@_here_
  - _self_

model: rgsm               # iterations: 1 round, build_safety_layer's default (rgsm3 sets 3)

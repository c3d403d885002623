# Rival semi-gnostic safety model: g_k(s, s^R), own action only (thesis eq. 3.2-3.4).
defaults:
  - /safety_layer@_here_
  - _self_

model: rsgsm

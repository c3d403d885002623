# Rival agnostic safety model: g_k(x_i, v_i) (thesis §3.2.1); with one agent this is Dalal's layer.
defaults:
  - /safety_layer@_here_
  - _self_

model: rasm

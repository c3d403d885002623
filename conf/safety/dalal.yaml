# Dalal et al.'s safety layer: the rival-agnostic model, meant for the single-agent arena (agents=1).
defaults:
  - /safety_layer@_here_
  - _self_

model: rasm

# Dalal et al.'s safety layer: the rival-agnostic model, meant for the single-agent arena (agents=1).
defaults:
  - /safety_layer@_here_
  - _self_

model: rasm
label: dalal               # with one agent rasm is Dalal's layer: name the progress bar after it

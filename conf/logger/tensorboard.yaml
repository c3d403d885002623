# TorchRL tensorboard logger (the run directory always gets metrics.jsonl too).
kind: tensorboard
project: safe_marl
mode: null

# TorchRL csv logger (the run directory always gets metrics.jsonl too).
kind: csv
project: safe_marl
mode: null

# No logger: only the run directory's metrics.jsonl.
kind: none
project: safe_marl
mode: null

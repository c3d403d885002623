# In this process, on the lean step path (safe_marl/training/loop.py): one step of every batched env per
# iteration, the env's _step/_reset driven directly (exact resume, staggered starts with train.stagger).
kind: sync
workers: 1

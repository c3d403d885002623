# The learner's update: one hand-fused pass of every agent's DDPG/MADDPG losses (safe_marl.algorithms.DDPGAgents)
# on the preallocated replay (safe_marl.training.replay). The fast path: scripts/bench_update.py.
kind: fused

# Entry config: `python scripts/rollout.py` (random-policy rollout of the arena).
defaults:
  - env: reach
  - _self_

agents: 2      # number of agents N in the arena
seed: 0        # seeds the env's generator (and torch's global RNG)

rollout:
  steps: 1200  # env steps of the random-policy rollout (per env of the batch)

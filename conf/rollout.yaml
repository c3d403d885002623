# `python scripts/rollout.py`: a random-policy rollout of the arena of conf/config.yaml. It writes nothing, so it
# runs in the current directory instead of making a run folder.
defaults:
  - config
  - _self_

rollout:
  steps: 1200          # env steps of the random-policy rollout

hydra:
  run:
    dir: .

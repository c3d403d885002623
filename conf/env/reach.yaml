# The reach arena of the thesis (DESIGN.md §1); every value is the thesis text's (protocol=text). The defaults are
# safe_marl.envs.ReachEnv's arguments and safe_marl.envs.ArenaParams's fields, registered as schema/reach by
# safe_marl/structured_configs.py (their docstrings document each one); here only what training sets otherwise.
defaults:
  - /schema/reach@_here_
  - _self_

n_agents: ${agents}
num_envs: 20               # envs batched in one instance (training steps are counted over all of them)
seed: ${seed}

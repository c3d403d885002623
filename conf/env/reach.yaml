# The reach arena of the thesis (DESIGN.md §1); every value is the thesis text's (protocol=text). The defaults are
# safe_marl.envs.ReachEnv's arguments and safe_marl.envs.ArenaParams's fields (conf's schema/reach, generated from
# them; their docstrings document each one, README.md lists them): only what training sets differently is here.
defaults:
  - /schema/reach@_here_
  - _self_

n_agents: ${agents}
num_envs: 20               # envs batched in one instance (training steps are counted over all of them)
seed: ${seed}

# An env of one's own, from a config folder of one's own (tests/test_own_env.py): a TorchRL EnvBase that meets the
# safe env contract (docs/env_contract.md), with 3-D actions. Chosen by hydra.searchpath=[file://<this folder's
# parent>] env=toy, with tests/ importable.
_target_: toy_env.ToyReach
n_agents: ${agents}
action_dim: 3
num_envs: 8
max_steps: 40
seed: ${seed}

# VMAS passage (optional extra: pip install 'safe_marl[vmas]'): 5 sphere agents in formation cross a wall through one
# gap to their goals; run it with agents=5 (the task has 5). Signals: one separation row per rival and one for the
# nearest wall box (a hard row of the joint projection), at the look-ahead points; cost: contacts (docs/vmas.md).
_target_: safe_marl.envs.vmas_tasks.SafeVmasEnv
scenario: passage
n_agents: ${agents}
num_envs: 32
max_steps: 100
seed: ${seed}
margin: 0.01
lookahead: 0.3
contact: 0.0             # overlap, as VMAS passage penalises it
scenario_kwargs: {}

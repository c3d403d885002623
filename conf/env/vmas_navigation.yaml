# VMAS navigation (optional extra: pip install 'safe_marl[vmas]'): N sphere agents each reach their own goal in an
# open plane and must not collide. safe_marl.envs.vmas_tasks.SafeVmasEnv writes the safe env contract's keys:
# state (p, v), one separation signal per rival at the look-ahead points p + lookahead * v, and the contacts as
# cost (docs/vmas.md). VMAS cannot snapshot its world: a resumed run restarts its episodes.
_target_: safe_marl.envs.vmas_tasks.SafeVmasEnv
scenario: navigation
n_agents: ${agents}
num_envs: 32             # envs batched in one VMAS world (training steps are counted over all of them)
max_steps: 100           # episode length (the transform truncates there)
seed: ${seed}
margin: 0.02             # separation kept beyond contact, surface to surface
lookahead: 0.3           # tau of the look-ahead point: 0.075 / 0.25 cancels VMAS's velocity drift (drag 0.25)
contact: 0.005           # surface distance counted as a collision (VMAS navigation's own threshold)
scenario_kwargs: {}      # further VMAS scenario options (e.g. {agent_radius: 0.1, shared_rew: true})

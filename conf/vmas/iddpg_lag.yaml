# @package _global_
# VMAS study: Lagrangian IDDPG, its cost the agent's contacts, held to d contact-steps per agent and episode.
defaults:
  - override /algo: iddpg_lag

algo:
  cost_limit: 1.0

# MADDPG: independent actors, each agent's critic sees every agent's observation and action.
defaults:
  - iddpg
  - _self_

centralised: true
# replay must stay shared: the centralised critic reads one joint transition (per_agent raises an error)

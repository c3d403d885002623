# MADDPG: independent actors, each agent's critic sees every agent's observation and action.
defaults:
  - iddpg
  - _self_

centralised: true

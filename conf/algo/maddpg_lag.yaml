# Lagrangian MADDPG: MADDPG's centralised critics, each with a centralised cost critic, and one lambda_i per agent.
defaults:
  - maddpg
  - _self_

lagrangian: true

# Lagrangian independent DDPG (ours, not in the thesis; the baseline of issue 24): each agent learns a cost critic
# Q^c_i beside Q_i and maximises Q_i - lambda_i Q^c_i, with lambda_i >= 0 by dual ascent on its episode cost.
defaults:
  - iddpg
  - _self_

lagrangian: true

# TD3 (Fujimoto et al. 2018) per agent on TorchRL's TD3Loss: twin critics, target policy smoothing, delayed actor.
# Runs on loss=torchrl only (set here); the DDPG settings of iddpg apply.
defaults:
  - iddpg
  - override /loss@_global_.loss: torchrl   # and with it collector=torchrl
  - _self_

_target_: safe_marl.algorithms.TD3Settings
policy_noise: 0.2          # std of the target action's smoothing noise
noise_clip: 0.5            # that noise is clipped to +-noise_clip
policy_delay: 2            # the actor and the targets step every policy_delay critic updates

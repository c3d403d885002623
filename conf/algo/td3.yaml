# TD3 (Fujimoto et al. 2018) per agent on TorchRL's TD3Loss: twin critics, target policy smoothing, delayed actor.
# Every value is a default of safe_marl.algorithms.TD3Settings (schema/td3): iddpg's, plus policy_noise,
# noise_clip and policy_delay. It trains on loss=torchrl only, chosen here (and with it collector=torchrl).
defaults:
  - /schema/td3@_here_
  - override /loss@_global_.loss: torchrl
  - _self_

# TorchRL's own training stack (safe_marl.algorithms.TorchRLAgents): DDPGLoss for the agent group (TD3Loss with
# algo=td3), SoftUpdate, torch Adam, a TorchRL TensorDictReplayBuffer on a LazyTensorStorage, and TorchRL's
# Collector (collector=torchrl, set here). The path to plug in another TorchRL loss; the fused one is faster.
defaults:
  - override /collector@_global_.collector: torchrl

kind: torchrl

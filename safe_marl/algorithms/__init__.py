"""Learners for an agent group: independent DDPG and MADDPG (as published) on one fused update for all agents,
and the same learners (plus TD3) on TorchRL's own losses (``loss=torchrl``)."""

from safe_marl.algorithms.ddpg import DDPGAgents
from safe_marl.algorithms.learners import LOSSES, build_learner, check_learner
from safe_marl.algorithms.modules import DirectStart, KeyModule, UniformStart
from safe_marl.algorithms.nets import Actor, AgentLinear, Critic
from safe_marl.algorithms.settings import DDPGSettings, TD3Settings
from safe_marl.algorithms.torchrl_learner import TD3Agents, TorchRLAgents

__all__ = ["LOSSES", "Actor", "AgentLinear", "Critic", "DDPGAgents", "DDPGSettings", "DirectStart", "KeyModule",
           "TD3Agents", "TD3Settings", "TorchRLAgents", "UniformStart", "build_learner", "check_learner"]

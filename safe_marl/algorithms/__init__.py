"""Learners for an agent group: independent DDPG and MADDPG on TorchRL's DDPGLoss."""

from safe_marl.algorithms.ddpg import DDPGAgents, DDPGSettings, KeyModule, UniformStart
from safe_marl.algorithms.nets import Actor, AgentLinear, Critic

__all__ = ["Actor", "AgentLinear", "Critic", "DDPGAgents", "DDPGSettings", "KeyModule", "UniformStart"]

"""Learners for an agent group: independent DDPG and MADDPG (as published), one fused update for all agents."""

from safe_marl.algorithms.ddpg import DDPGAgents
from safe_marl.algorithms.modules import DirectStart, KeyModule, UniformStart
from safe_marl.algorithms.nets import Actor, AgentLinear, Critic
from safe_marl.algorithms.settings import DDPGSettings

__all__ = ["Actor", "AgentLinear", "Critic", "DDPGAgents", "DDPGSettings", "DirectStart", "KeyModule", "UniformStart"]

"""Actor and critic networks of N independent agents, evaluated for all agents in one pass.

Every layer holds one weight matrix per agent, stacked on a leading agent dimension, so a batch
``(*batch, N, features)`` goes through all agents' networks with one batched matmul per layer (no Python loop
over agents) while each agent's parameters, gradients and Adam moments stay its own. Inside a network the
activations are agent-major ``(N, M, features)``: one transpose in and one out instead of one per layer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def to_agent_major(x: Tensor) -> Tensor:
    """``(*batch, N, f) -> (N, M, f)`` with ``M = prod(batch)``."""
    return x.reshape(-1, *x.shape[-2:]).transpose(0, 1)


def from_agent_major(x: Tensor, batch: torch.Size) -> Tensor:
    """``(N, M, f) -> (*batch, N, f)``."""
    return x.transpose(0, 1).reshape(*batch, x.shape[0], x.shape[2])


class AgentLinear(nn.Module):
    """``N`` independent ``nn.Linear(in_dim, out_dim)`` on agent-major input: ``(N, M, in_dim) -> (N, M, out_dim)``.

    Args:
        n_agents: ``N``.
        in_dim, out_dim: feature sizes.
        init: half-width of a uniform init of weights and biases; ``None`` is ``nn.Linear``'s default.
    """

    def __init__(self, n_agents: int, in_dim: int, out_dim: int, init: float | None = None):
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim) if init is None else init
        self.weight = nn.Parameter(torch.empty(n_agents, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n_agents, out_dim).uniform_(-bound, bound))

    def forward(self, x: Tensor) -> Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


def _mlp(n_agents: int, dims: Sequence[int], last_init: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        last = i == len(dims) - 2
        layers.append(AgentLinear(n_agents, a, b, init=last_init if last else None))
        if not last:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policies ``mu_i(o_i) = tanh(MLP_i(o_i))``: ``(*batch, N, obs_dim) -> (*batch, N, act_dim)``.

    Args:
        n_agents, obs_dim, act_dim: sizes.
        hidden: hidden layer sizes (thesis: ``[128, 64]``), ReLU.
        last_init: uniform init of the last layer (DDPG's ``3e-3``).
    """

    def __init__(self, n_agents: int, obs_dim: int, act_dim: int = 2, hidden: Sequence[int] = (128, 64),
                 last_init: float = 3e-3):
        super().__init__()
        self.net = _mlp(n_agents, [obs_dim, *hidden, act_dim], last_init)

    def forward(self, observation: Tensor) -> Tensor:
        return from_agent_major(torch.tanh(self.net(to_agent_major(observation))), observation.shape[:-2])


class Critic(nn.Module):
    """Q-functions ``Q_i(o, a)``: observation and action each through a 64-unit layer, concatenated, then an MLP.

    ``centralised=False`` (independent DDPG): ``Q_i`` sees agent i's own observation and action.
    ``centralised=True`` (MADDPG): every ``Q_i`` sees all agents' observations and actions.

    Args:
        n_agents, obs_dim, act_dim: per-agent sizes.
        obs_hidden, act_hidden: widths of the observation and action branches (thesis: 64, 64).
        hidden: sizes after the concatenation (thesis: ``[128, 32]``), then one output.
        centralised: MADDPG critic.
        last_init: uniform init of the output layer.

    Shapes: ``observation (*batch, N, obs_dim)``, ``action (*batch, N, act_dim)`` -> ``(*batch, N, 1)``.
    """

    def __init__(self, n_agents: int, obs_dim: int, act_dim: int = 2, obs_hidden: int = 64, act_hidden: int = 64,
                 hidden: Sequence[int] = (128, 32), centralised: bool = False, last_init: float = 3e-3):
        super().__init__()
        self.n_agents, self.centralised = n_agents, centralised
        scale = n_agents if centralised else 1
        self.obs_branch = AgentLinear(n_agents, obs_dim * scale, obs_hidden)
        self.act_branch = AgentLinear(n_agents, act_dim * scale, act_hidden)
        self.head = _mlp(n_agents, [obs_hidden + act_hidden, *hidden, 1], last_init)

    def _inputs(self, x: Tensor) -> Tensor:
        if not self.centralised:
            return x
        return x.flatten(-2).unsqueeze(-2).expand(*x.shape[:-2], self.n_agents, -1)

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        o = torch.relu(self.obs_branch(to_agent_major(self._inputs(observation))))
        a = torch.relu(self.act_branch(to_agent_major(self._inputs(action))))
        return from_agent_major(self.head(torch.cat((o, a), dim=-1)), observation.shape[:-2])

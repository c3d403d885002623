"""Actor and critic networks of N agents, evaluated for all agents in one pass.

Every layer holds one weight matrix per agent, stacked on a leading agent dimension (``weight (N, in, out)``,
``bias (N, 1, out)``), so a batch goes through all agents' networks with one ``baddbmm`` per layer (no Python
loop over agents) while each agent's parameters, gradients and Adam moments stay its own. Inside a network the
activations are agent-major ``(N, M, features)``: one transpose in and one out instead of one per layer.

The pure functions :func:`actor_forward` and :func:`critic_forward` take the layers' tensors as a flat list
``[w_0, b_0, w_1, b_1, ...]``, so the fused update can run them on parameters, on target copies, or on
gradient-free aliases of the same weights.

Init (``init``): ``default`` is the DDPG paper's: hidden weights and biases ``U(±1/sqrt(in_features))``
(PyTorch's ``nn.Linear`` default), the output layer's weights and biases ``U(±3e-3)``. ``thesis_code``
reproduces the original code's init *on purpose* (DESIGN.md §6 row 9), including its slip: hidden weights
``U(±1/sqrt(out_features))`` (its ``fanin_init`` read ``weight.size()[0]``, which is the *output* size of an
``nn.Linear``), output weights ``U(±3e-3)``, and every bias at PyTorch's default ``U(±1/sqrt(in_features))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

INITS = ("default", "thesis_code")
LAST_BOUND = 3e-3


def to_agent_major(x: Tensor) -> Tensor:
    """``(*batch, N, f) -> (N, M, f)`` with ``M = prod(batch)`` (a view when it can be)."""
    if x.dim() == 3:  # one batch dimension: the reshape would be the identity (a call saved per step)
        return x.transpose(0, 1)
    return x.reshape(-1, *x.shape[-2:]).transpose(0, 1)


def from_agent_major(x: Tensor, batch: torch.Size) -> Tensor:
    """``(N, M, f) -> (*batch, N, f)``."""
    if len(batch) == 1:  # the reshape would keep the transposed view as it is
        return x.transpose(0, 1)
    return x.transpose(0, 1).reshape(*batch, x.shape[0], x.shape[2])


def init_bounds(init: str, in_dim: int, out_dim: int, last: bool) -> tuple[float, float]:
    """Half-widths ``(weight, bias)`` of the uniform init of one layer (see the module docstring)."""
    if init not in INITS:
        raise ValueError(f"unknown algo.init {init!r}; allowed: {', '.join(map(repr, INITS))}")
    default = 1.0 / math.sqrt(in_dim)
    if init == "default":
        return (LAST_BOUND, LAST_BOUND) if last else (default, default)
    return (LAST_BOUND if last else 1.0 / math.sqrt(out_dim)), default


def _uniform(*shape: int, bound: float) -> Tensor:
    return torch.empty(*shape).uniform_(-bound, bound)


class AgentLinear(nn.Module):
    """``N`` independent ``nn.Linear(in_dim, out_dim)`` on agent-major input: ``(N, M, in_dim) -> (N, M, out_dim)``.

    Args:
        n_agents: ``N``.
        in_dim, out_dim: feature sizes.
        bounds: half-widths ``(weight, bias)`` of the uniform init (the weight is drawn first).
    """

    def __init__(self, n_agents: int, in_dim: int, out_dim: int, bounds: tuple[float, float]):
        super().__init__()
        self.weight = nn.Parameter(_uniform(n_agents, in_dim, out_dim, bound=bounds[0]))
        self.bias = nn.Parameter(_uniform(n_agents, 1, out_dim, bound=bounds[1]))

    @classmethod
    def of(cls, weight: Tensor, bias: Tensor) -> AgentLinear:
        """The layer with these initial values (no random draw).

        Args:
            weight: ``(N, in_dim, out_dim)``, the layer's weight (wrapped, not copied).
            bias: ``(N, 1, out_dim)``, its bias.

        Returns:
            The ``AgentLinear``.
        """
        layer = cls.__new__(cls)
        nn.Module.__init__(layer)
        layer.weight, layer.bias = nn.Parameter(weight), nn.Parameter(bias)
        return layer

    def forward(self, x: Tensor) -> Tensor:
        """Agent ``i``'s layer on its rows: ``x`` ``(N, M, in_dim)`` -> ``(N, M, out_dim)``."""
        return torch.baddbmm(self.bias, x, self.weight)


def _mlp(n_agents: int, dims: Sequence[int], init: str) -> list[AgentLinear]:
    return [AgentLinear(n_agents, a, b, init_bounds(init, a, b, last=i == len(dims) - 2))
            for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))]


def _flat(layers: Sequence[nn.Module]) -> list[Tensor]:
    return [t for layer in layers for t in (layer.weight, layer.bias)]


def _share_buffer(layers: Sequence[nn.Module], buffer: Tensor | None) -> Tensor:
    """Rebind every layer's weight and bias to views of one contiguous buffer (their values copied into it)."""
    tensors = _flat(layers)
    if buffer is None:
        buffer = torch.cat([t.detach().reshape(-1) for t in tensors])
    offset = 0
    for layer in layers:
        for name in ("weight", "bias"):
            old = getattr(layer, name)
            view = buffer[offset: offset + old.numel()].view_as(old)
            setattr(layer, name, nn.Parameter(view, requires_grad=old.requires_grad))
            offset += old.numel()
    return buffer


def tile_heads(x: Tensor, heads: int) -> Tensor:
    """Agent-major ``(N, M, f) -> (H N, M, f)``: the same rows for every head of a stacked critic."""
    return x if heads == 1 else x.repeat(heads, 1, 1)


def actor_forward(params: Sequence[Tensor], obs: Tensor) -> Tensor:
    """``tanh(MLP(obs))`` with ReLU hidden layers: agent-major ``(N, M, obs_dim) -> (N, M, act_dim)``."""
    x, last = obs, len(params) // 2 - 1
    for i in range(last):
        x = torch.baddbmm(params[2 * i + 1], x, params[2 * i]).relu_()
    return torch.baddbmm(params[-1], x, params[-2]).tanh_()


def critic_forward(params: Sequence[Tensor], x: Tensor, block_mask: Tensor | None = None) -> Tensor:
    """The critic on ``x = [obs_in, act_in]`` agent-major ``(N, M, obs_in + act_in) -> (N, M, 1)``.

    The first layer is the block-diagonal fusion of the observation and action branches (their ReLU outputs
    side by side are the concatenation the head reads). ``block_mask`` multiplies its weight where gradients
    flow to it, so the off-diagonal blocks get exactly zero gradient and stay zero.
    """
    last = len(params) // 2 - 1
    for i in range(last):
        w = params[0] * block_mask if i == 0 and block_mask is not None else params[2 * i]
        x = torch.baddbmm(params[2 * i + 1], x, w).relu_()
    return torch.baddbmm(params[-1], x, params[-2])


class Actor(nn.Module):
    """Deterministic policies ``mu_i(o_i) = tanh(MLP_i(o_i))``: ``(*batch, N, obs_dim) -> (*batch, N, act_dim)``.

    Args:
        n_agents, obs_dim, act_dim: sizes.
        hidden: hidden layer sizes (thesis: ``[128, 64]``), ReLU.
        init: ``default`` or ``thesis_code`` (module docstring).
    """

    def __init__(self, n_agents: int, obs_dim: int, act_dim: int = 2, hidden: Sequence[int] = (128, 64),
                 init: str = "default"):
        super().__init__()
        self.layers = nn.ModuleList(_mlp(n_agents, [obs_dim, *hidden, act_dim], init))

    def flat_params(self) -> list[Tensor]:
        """The parameters as a list.

        Returns:
            ``[w_0, b_0, w_1, b_1, ...]`` (weights ``(N, in, out)``, biases ``(N, 1, out)``), the order
                :func:`actor_forward` reads.
        """
        return _flat(self.layers)

    def share_buffer_(self, buffer: Tensor | None = None) -> Tensor:
        """Make the parameters views of one flat buffer (returned; ``buffer`` to adopt another one's values).

        One tensor per network lets Adam and the polyak step run one kernel each. Call it after ``.to()``.

        Args:
            buffer: a flat tensor of the parameters' total size whose values the parameters take (e.g. another
                network's buffer, for a target), or ``None``: a new buffer holding the current values.

        Returns:
            The flat buffer, 1-D, the parameters in :meth:`flat_params` order.
        """
        return _share_buffer(self.layers, buffer)

    def forward(self, observation: Tensor) -> Tensor:
        """Every agent's action: ``observation`` ``(*batch, N, obs_dim)`` -> ``(*batch, N, act_dim)`` in ``[-1, 1]``."""
        out = actor_forward(self.flat_params(), to_agent_major(observation))
        return from_agent_major(out, observation.shape[:-2])


class Critic(nn.Module):
    """Q-functions ``Q_i(o, a)``: observation and action each through a 64-unit ReLU layer, concatenated, then an MLP.

    ``centralised=False`` (independent DDPG): ``Q_i`` sees agent i's own observation and action.
    ``centralised=True`` (MADDPG): every ``Q_i`` sees all agents' observations and actions.

    The two branches are stored as one block-diagonal layer ``[[W_o, 0], [0, W_a]]`` on ``[obs_in, act_in]``
    (one matmul instead of two plus a concatenation). The forward multiplies that weight by its block mask, so
    the off-diagonal blocks get exactly zero gradient: under Adam they stay exactly zero, and the network is
    the two-branch one however it is trained.

    ``heads > 1`` stacks that many critics per agent on the leading dimension, head-major (``H N`` weight sets:
    every agent's head 0, then every agent's head 1): the Lagrangian learner's reward and cost critics are one
    network, evaluated by the same matmuls.

    Args:
        n_agents, obs_dim, act_dim: per-agent sizes.
        obs_hidden, act_hidden: widths of the observation and action branches (thesis: 64, 64).
        hidden: sizes after the concatenation (thesis: ``[128, 32]``), then one output.
        centralised: MADDPG critic.
        init: ``default`` or ``thesis_code`` (module docstring); the branches are hidden layers.
        heads: critics per agent.

    Shapes: ``observation (*batch, N, obs_dim)``, ``action (*batch, N, act_dim)`` -> ``(*batch, N, H)``.
    """

    def __init__(self, n_agents: int, obs_dim: int, act_dim: int = 2, obs_hidden: int = 64, act_hidden: int = 64,
                 hidden: Sequence[int] = (128, 32), centralised: bool = False, init: str = "default", heads: int = 1):
        super().__init__()
        self.n_agents, self.centralised, self.heads = n_agents, centralised, heads
        scale = n_agents if centralised else 1
        self.obs_in, self.act_in = obs_dim * scale, act_dim * scale
        self.obs_hidden, self.act_hidden = obs_hidden, act_hidden
        # one full critic per head, drawn in turn (head 0 draws as a one-head critic does), stacked head-major
        drawn = [self._draw(n_agents, obs_hidden, act_hidden, hidden, init) for _ in range(heads)]
        self.branches = AgentLinear.of(*(torch.cat([d[0][k] for d in drawn]) for k in range(2)))
        self.head = nn.ModuleList(AgentLinear.of(*(torch.cat([d[1][layer][k] for d in drawn]) for k in range(2)))
                                  for layer in range(len(drawn[0][1])))
        mask = torch.zeros_like(self.branches.weight[:1])
        mask[:, : self.obs_in, :obs_hidden] = 1
        mask[:, self.obs_in:, obs_hidden:] = 1
        self.register_buffer("block_mask", mask, persistent=False)

    def _draw(self, n_agents: int, obs_hidden: int, act_hidden: int, hidden: Sequence[int], init: str):
        """One head's initial ``(branch weight, branch bias)`` and ``[(weight, bias)]`` of the layers after them."""
        # drawn in the order of two separate branch layers (weight, bias, weight, bias)
        obs = AgentLinear(n_agents, self.obs_in, obs_hidden, init_bounds(init, self.obs_in, obs_hidden, False))
        act = AgentLinear(n_agents, self.act_in, act_hidden, init_bounds(init, self.act_in, act_hidden, False))
        weight = torch.zeros(n_agents, self.obs_in + self.act_in, obs_hidden + act_hidden)
        weight[:, : self.obs_in, :obs_hidden] = obs.weight.data
        weight[:, self.obs_in:, obs_hidden:] = act.weight.data
        branches = (weight, torch.cat((obs.bias.data, act.bias.data), dim=-1))
        return branches, [(layer.weight.data, layer.bias.data)
                          for layer in _mlp(n_agents, [obs_hidden + act_hidden, *hidden, 1], init)]

    def flat_params(self) -> list[Tensor]:
        """The parameters as a list.

        Returns:
            ``[w_0, b_0, w_1, b_1, ...]`` (the fused branch layer first), the order :func:`critic_forward` reads.
        """
        return _flat([self.branches, *self.head])

    def share_buffer_(self, buffer: Tensor | None = None) -> Tensor:
        """As :meth:`Actor.share_buffer_`.

        Args:
            buffer: a flat tensor whose values the parameters take, or ``None`` (a new one).

        Returns:
            The flat buffer, 1-D.
        """
        return _share_buffer([self.branches, *self.head], buffer)

    def branch_weights(self) -> tuple[Tensor, Tensor]:
        """The two branch weights, as views of the fused layer's diagonal blocks.

        Returns:
            The observation branch's ``(H N, obs_in, obs_hidden)`` and the action branch's
                ``(H N, act_in, act_hidden)`` (``H = heads``).
        """
        w = self.branches.weight
        return w[:, : self.obs_in, : self.obs_hidden], w[:, self.obs_in:, self.obs_hidden:]

    def inputs(self, observation: Tensor, action: Tensor) -> Tensor:
        """The agent-major input rows of :func:`critic_forward`.

        Args:
            observation: ``(*batch, N, obs_dim)``.
            action: ``(*batch, N, act_dim)``.

        Returns:
            ``(H N, M, obs_in + act_in)`` with ``M = prod(*batch)``: each agent's own ``[o_i, a_i]``, or with
                ``centralised`` every agent's observations then actions, the same for every head.
        """
        if self.centralised:
            joint = torch.cat((observation.flatten(-2), action.flatten(-2)), dim=-1)
            return joint.reshape(1, -1, self.obs_in + self.act_in).expand(self.heads * self.n_agents, -1, -1)
        return tile_heads(to_agent_major(torch.cat((observation, action), dim=-1)), self.heads)

    def forward(self, observation: Tensor, action: Tensor) -> Tensor:
        """Every agent's Q-values.

        Args:
            observation: ``(*batch, N, obs_dim)``.
            action: ``(*batch, N, act_dim)``.

        Returns:
            ``(*batch, N, H)``: head ``h`` of agent ``i`` in ``[..., i, h]``.
        """
        out = critic_forward(self.flat_params(), self.inputs(observation, action), self.block_mask)
        if self.heads > 1:  # (H N, M, 1) -> (N, M, H)
            out = out.view(self.heads, self.n_agents, -1).permute(1, 2, 0)
        return from_agent_major(out, observation.shape[:-2])

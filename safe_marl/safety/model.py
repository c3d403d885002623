"""Learned linear safety-signal models: ``c_k(s') ~ c_k(s) + g_k(z)^T a [+ g^R_k(z)^T a^R]`` (thesis eq. 2.3, 3.2, 3.5).

One :class:`HeadBank` evaluates all ``K`` per-signal MLPs of every agent in a few batched matmuls; the
:class:`ConstraintModel` picks each model's input ``z`` from the agents' states. For ``rgsm`` each signal's MLP
also outputs the rival-action gradients ``g^R_k``: eq. 3.5 writes ``g`` and ``g^R`` with the same weights ``w_i``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from safe_marl.contract import rival_index
from safe_marl.compat import buffer, child, own_parameters

MODELS = ("rasm", "rsgsm", "rgsm")
INPUTS = ("state", "positions")  # what z holds of each agent: (x, v), or x alone (the original code, DESIGN §6 row 10)
INITS = ("default", "thesis_code")  # DESIGN §6 row 9


def _check_hidden(hidden: Sequence[int]) -> tuple[int, ...]:
    try:
        sizes = tuple(hidden)
    except TypeError:
        sizes = None
    if sizes is None or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in sizes):
        shown = list(sizes) if sizes is not None else hidden
        raise ValueError(f"safety.hidden must be a list of positive integers, got {shown!r}")
    return sizes


class HeadBank(nn.Module):
    """``H`` independent MLPs ``in -> hidden... -> out`` (ReLU) evaluated together, optionally per group.

    ``init="default"``: hidden layers use ``nn.Linear``'s default initialisation (weights and biases
    ``U(±1/sqrt(fan_in))``); the last layer's weights and bias are uniform in ``±last_init`` (DDPG's
    small-output init). ``init="thesis_code"`` is what the original code did (DESIGN §6 row 9): hidden weights
    ``U(0, 1)``, last weights ``U(±last_init)``, every bias ``nn.Linear``'s default ``U(±1/sqrt(fan_in))``.

    Args:
        n_heads: ``H``, one MLP per safety signal.
        in_dim, out_dim: input and output sizes of each MLP.
        hidden: hidden layer sizes (positive integers; empty: a linear map).
        n_groups: ``G`` independent copies of the bank (1 = shared by all agents, N = one per agent).
        last_init: half-width of the last layer's uniform initialisation.
        init: ``"default"`` or ``"thesis_code"``.

    Raises:
        ValueError: an unknown ``init``, or ``hidden`` not a sequence of positive integers.
    """

    def __init__(
        self,
        n_heads: int,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int] = (10, 10),
        n_groups: int = 1,
        last_init: float = 3e-3,
        init: str = "default",
    ):
        super().__init__()
        if init not in INITS:
            raise ValueError(f"unknown safety.init {init!r}; allowed: {', '.join(map(repr, INITS))}")
        dims = [in_dim, *_check_hidden(hidden), out_dim]
        self.n_heads = n_heads
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for layer, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:])):
            last, default = layer == len(dims) - 2, 1.0 / math.sqrt(fan_in)
            if last:
                w_low, w_high = -last_init, last_init
            else:
                w_low, w_high = (0.0, 1.0) if init == "thesis_code" else (-default, default)
            b_bound = last_init if last and init == "default" else default
            self.weights.append(nn.Parameter(torch.empty(n_groups, n_heads, fan_in, fan_out).uniform_(w_low, w_high)))
            self.biases.append(nn.Parameter(torch.empty(n_groups, n_heads, 1, fan_out).uniform_(-b_bound, b_bound)))

    def forward(self, z: Tensor) -> Tensor:
        """Evaluate every head on every row of its group.

        The heads' layers run as one matmul each: the first on the shared input with all heads' weights side
        by side, the next ones with block-diagonal weights (cheaper on the CPU than H small matmuls).

        Args:
            z: ``(G, M, in_dim)`` rows of each group.

        Returns:
            ``(G, M, H, out_dim)``.
        """
        return self.flat(z).view(z.shape[0], z.shape[1], self.n_heads, -1)

    def flat(self, z: Tensor) -> Tensor:
        """:meth:`forward` with the heads' outputs side by side (no reshape: what the constraint model reads).

        Args:
            z: ``(G, M, in_dim)`` rows of each group.

        Returns:
            ``(G, M, H out_dim)``: head ``h``'s output in columns ``h out_dim .. (h + 1) out_dim - 1``.
        """
        (weight, bias), *rest = self._matrices()
        x = torch.bmm(z, weight).add_(bias)
        for weight, bias in rest:
            x = torch.bmm(torch.relu_(x), weight).add_(bias)
        return x

    def invalidate(self) -> None:
        """Drop the cached layer matrices of :meth:`_matrices` (they are rebuilt on the next call)."""
        self.__dict__.pop("_cached", None)

    def _matrices(self) -> list[tuple[Tensor, Tensor]]:
        """Each layer as one ``(G, in, out)`` matrix (all heads side by side, then block-diagonal) and its bias.

        Without gradients (the safety layer's inference) the matrices are cached: building the block-diagonal
        weights is most of the cost of a small batch. The cache is used only while every parameter is the same
        object at the same address and holds the values the matrices were built from (compared with a copy
        where the matrix is a copy). Version counters do not do: a write through ``p.data`` (``p.data.mul_(3)``,
        the common hand-made polyak step) bumps none.
        """
        grad = torch.is_grad_enabled()
        params = (*own_parameters(self.weights), *own_parameters(self.biases))
        if not grad:
            cached = self.__dict__.get("_cached")
            if cached is not None and _unchanged(params, *cached[:3]):
                return cached[3]
        first = self.weights[0]
        g, h, fan_in, fan_out = first.shape
        matrices = [(first.permute(0, 2, 1, 3).reshape(g, fan_in, h * fan_out), self._bias(0))]
        eye = torch.eye(h, dtype=first.dtype, device=first.device)
        for layer, w in enumerate(self.weights[1:], start=1):
            block = torch.einsum("hk,ghio->ghiko", eye, w).reshape(g, h * w.shape[2], h * w.shape[3])
            matrices.append((block, self._bias(layer)))
        if not grad:
            # a copy of every parameter whose matrix is a copy (the weights; the biases' are views, unless the
            # parameter is not contiguous) to compare: a view follows any write into its parameter by itself
            views = {p.data_ptr() for layer in matrices for p in layer}
            copied = [(p, p.detach().clone()) for p in params if p.data_ptr() not in views]
            self._cached = (params, [p.data_ptr() for p in params], copied, matrices)
        return matrices

    def _bias(self, layer: int) -> Tensor:
        b = self.biases[layer]  # (G, H, 1, out)
        return b.transpose(1, 2).reshape(b.shape[0], 1, -1)


def _unchanged(params: tuple[Tensor, ...], cached: tuple[Tensor, ...], addresses: list[int],
               copied: list[tuple[Tensor, Tensor]]) -> bool:
    """Whether ``params`` are the cached objects at the cached addresses, and each ``(parameter, copy)`` of
    ``copied`` still holds the copy's values."""
    if len(params) != len(cached):
        return False
    for p, q, address in zip(params, cached, addresses):
        if p is not q or p.data_ptr() != address:
            return False
    for p, copy in copied:
        if not torch.equal(p, copy):
            return False
    return True


class LinearSignalModel(nn.Module):
    """What every signal model shares: ``forward(state) -> (g, g^R | None)`` and the linear prediction from it.

    Subclasses set ``kind``, ``n_agents``, ``n_signals``, ``rival_dim`` (``2 (N - 1)`` when the model gives
    ``g^R``, else 0) and the buffer ``rivals`` (:func:`~safe_marl.contract.rival_index`).
    """

    rival_dim: int

    @property
    def uses_rival_actions(self) -> bool:
        """Whether the model gives rival-action gradients ``g^R`` (``rgsm`` with more than one agent)."""
        return self.rival_dim > 0

    def rival_actions(self, action: Tensor) -> Tensor:
        """Each agent's rivals' actions in rival order: ``(*batch, N, A)`` -> ``(*batch, N, A (N - 1))``."""
        # index_select copies the same values as ``action[..., self.rivals, :]`` at a fraction of the cost
        n, r = self.rivals.shape
        return action.index_select(-2, self.rivals.view(-1)).view(*action.shape[:-2], n, r * action.shape[-1])

    def predict(self, state: Tensor, constraint: Tensor, action: Tensor) -> Tensor:
        """Next-step signals under the linear model: ``c(s) + g^T a [+ g^R^T a^R]`` -> ``(*batch, N, K)``.

        Args:
            state: the agents' states ``(*batch, N, S)``.
            constraint: the observed signals ``c(s)`` ``(*batch, N, K)``.
            action: the agents' actions ``(*batch, N, A)``.

        Returns:
            The predicted ``c(s')`` ``(*batch, N, K)``.
        """
        g, g_rival = self(state)
        pred = constraint + (g @ action.unsqueeze(-1)).squeeze(-1)
        if g_rival is not None:
            pred = pred + (g_rival @ self.rival_actions(action).unsqueeze(-1)).squeeze(-1)
        return pred


class ConstraintModel(LinearSignalModel):
    """Per-agent gradients ``g_k`` (and ``g^R_k`` for ``rgsm``) of the linearised safety signals.

    ``z`` is the agent's own state ``(x_i, v_i)`` for ``rasm``, and its own followed by its rivals' states (in
    :func:`~safe_marl.contract.rival_index` order) for ``rsgsm`` and ``rgsm``. With
    ``inputs="positions"`` every state is cut to its position ``x`` (the original code, DESIGN §6 row 10:
    ``rasm`` sees ``x_i`` alone, ``rsgsm`` ``(x_i, x_rivals)``).

    Args:
        kind: ``"rasm"``, ``"rsgsm"`` or ``"rgsm"``.
        n_agents: ``N``.
        n_signals: ``K`` signals per agent.
        hidden: hidden sizes of each per-signal MLP.
        shared: one set of heads for all agents (default; the arena is symmetric) or one per agent.
        inputs: ``"state"`` (``(x, v)`` of each agent) or ``"positions"`` (``x`` only).
        init: the heads' initialisation, ``"default"`` or ``"thesis_code"`` (see :class:`HeadBank`).
        state_dim: ``S``, each agent's state size (the env's ``(group, "state")``; the arena's ``(x, v)``: 4).
        action_dim: ``A``, each agent's action size (the env's action spec; the arena's: 2).
        position_dim: the leading state dims that ``inputs="positions"`` keeps (default: half the state, the
            position of an ``(x, v)`` state).

    Raises:
        ValueError: an unknown ``kind``, ``inputs`` or ``init``; ``n_agents``, ``n_signals``, ``state_dim`` or
            ``action_dim`` below 1; ``position_dim`` outside ``1..state_dim``; a bad ``hidden``.
    """

    def __init__(
        self,
        kind: str,
        n_agents: int,
        n_signals: int,
        hidden: Sequence[int] = (10, 10),
        shared: bool = True,
        inputs: str = "state",
        init: str = "default",
        state_dim: int = 4,
        action_dim: int = 2,
        position_dim: int | None = None,
    ):
        super().__init__()
        if kind not in MODELS:
            raise ValueError(f"unknown safety model {kind!r}; allowed: {', '.join(map(repr, MODELS))}")
        if inputs not in INPUTS:
            raise ValueError(f"unknown safety.inputs {inputs!r}; allowed: {', '.join(map(repr, INPUTS))}")
        if n_agents < 1 or n_signals < 1:
            raise ValueError(f"n_agents and n_signals must be >= 1, got {n_agents} and {n_signals}")
        position_dim = state_dim // 2 if position_dim is None else position_dim
        if state_dim < 1 or action_dim < 1 or not 1 <= position_dim <= state_dim:
            raise ValueError(f"state_dim and action_dim must be >= 1 and position_dim in 1..state_dim, got "
                             f"{state_dim}, {action_dim} and {position_dim}")
        self.kind, self.n_agents, self.n_signals, self.shared = kind, n_agents, n_signals, shared
        self.state_dim, self.action_dim, self.position_dim = state_dim, action_dim, position_dim
        self.hidden, self.input_kind = _check_hidden(hidden), inputs
        per_agent = state_dim if inputs == "state" else position_dim
        in_dim = per_agent if kind == "rasm" else per_agent * n_agents
        self.rival_dim = action_dim * (n_agents - 1) if kind == "rgsm" else 0
        self.heads = HeadBank(
            n_signals, in_dim, action_dim + self.rival_dim, self.hidden, 1 if shared else n_agents, init=init
        )
        self.register_buffer("rivals", rival_index(n_agents), persistent=False)
        # rows of z in one gather: agent i's own state, then its rivals' (N N,)
        self.register_buffer("input_rows", torch.cat((torch.arange(n_agents).unsqueeze(1), self.rivals), 1).view(-1),
                             persistent=False)

    def inputs(self, state: Tensor) -> Tensor:
        """Model input ``z`` of every agent from all agents' states.

        With ``inputs="positions"`` each state is first cut to its leading dims: ``S'`` is ``position_dim``
        there, else ``S``.

        Args:
            state: all agents' states ``(*batch, N, S)``.

        Returns:
            ``(*batch, N, in_dim)``: agent ``i``'s own ``S'`` dims for ``rasm`` (``in_dim = S'``); for ``rsgsm``
                and ``rgsm`` its own followed by its rivals' in :func:`~safe_marl.contract.rival_index` order
                (``in_dim = N S'``).
        """
        if self.input_kind == "positions":
            state = state[..., :self.position_dim]
        if self.kind == "rasm":
            return state
        n = self.n_agents  # one index_select: the same copy as cat((state, state[..., rivals, :].flatten(-2)), -1)
        rows = buffer(self, "input_rows")  # skips Module.__getattr__, a slow lookup next to this small call
        return state.index_select(-2, rows).view(*state.shape[:-2], n, n * state.shape[-1])

    def _heads(self, z: Tensor) -> Tensor:
        batch, n = z.shape[:-2], z.shape[-2]
        heads = child(self, "heads")
        if self.shared:  # every agent's rows in one group: (1, M N, in) -> (1, M N, K, d)
            return heads.flat(z.reshape(1, -1, z.shape[-1])).view(*batch, n, self.n_signals, -1)
        rows = z.reshape(-1, n, z.shape[-1])  # (M, N, in)
        out = heads(rows.transpose(0, 1).contiguous()).transpose(0, 1)  # (N, M, K, d) -> (M, N, K, d)
        return out.reshape(*batch, n, self.n_signals, -1)

    def forward(self, state: Tensor) -> tuple[Tensor, Tensor | None]:
        """Gradients of the signals with respect to the own and the rivals' actions.

        Args:
            state: all agents' states ``(*batch, N, S)``.

        Returns:
            ``g`` ``(*batch, N, K, A)`` and, for ``rgsm`` with rivals, ``g^R`` ``(*batch, N, K, A (N - 1))``
                (rival actions in rival order), else ``None``.

        Raises:
            ValueError: ``state`` is not ``(*batch, N, S)`` for this model's ``N`` and ``S``.
        """
        if state.shape[-2:] != (self.n_agents, self.state_dim):
            raise ValueError(
                f"states must have shape (*batch, {self.n_agents}, {self.state_dim}), got {tuple(state.shape)}"
            )
        out = self._heads(self.inputs(state))
        if not self.rival_dim:
            return out, None
        return out[..., :self.action_dim], out[..., self.action_dim:]

    def config(self) -> dict:
        """What a checkpoint must match to be loaded into this model.

        Returns:
            ``{"kind", "n_agents", "n_signals", "hidden", "shared", "inputs"}`` as plain values.
        """
        return {"kind": self.kind, "n_agents": self.n_agents, "n_signals": self.n_signals,
                "hidden": list(self.hidden), "shared": self.shared, "inputs": self.input_kind}

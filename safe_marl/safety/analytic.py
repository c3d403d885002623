"""The arena's exact linearisation of its safety signals: the oracle signal model.

The dynamics are known (``x' = x + dt * a``), so the gradients of every signal with respect to the actions are
known in closed form. With ``Δ_d = x_i[d] - x_r[d]`` for the rival ``r`` of a separation row:

    box rows:         ``d(low - x_i[d]) / d a_i = -dt e_d``        ``d(x_i[d] - high) / d a_i = +dt e_d``
    separation rows:  ``d(sep - |Δ_d|) / d a_i = -dt sign(Δ_d) e_d``   ``d(sep - |Δ_d|) / d a_r = +dt sign(Δ_d) e_d``

``c(s') = c(s) + g^T a_i + g^R^T a^R`` is then exact for the box rows, and for a separation row as long as
``Δ_d`` keeps its sign over the step. It is exact in the *executed* action: under ``clip_actions=true`` the env
moves by ``dt * clip(a, -1, 1)``, so the prediction is exact only for actions inside the bounds, and a solver that
uses it must keep its solution inside them (the exact and joint solvers do). ``sign(0)`` is taken as ``+1``
(``-1`` for the higher-indexed agent of the pair), so that two agents at the same coordinate are pushed apart.
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.contract import rival_index
from safe_marl.safety.model import MODELS, LinearSignalModel

# the arena's per-agent state (x, v) and action (a velocity): this model is its exact linearisation
ARENA_STATE, ARENA_ACTION = 4, 2


def exact_signal_gradients(positions: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Exact gradients of every agent's signals with respect to its own and its rivals' actions.

    Args:
        positions: agent centres ``(*batch, N, 2)``.
        dt: the arena's integration step.

    Returns:
        ``g`` ``(*batch, N, K, 2)`` and ``g^R`` ``(*batch, N, K, 2 (N - 1))`` with ``K = 4 + 2 (N - 1)``, signal
            order of :class:`~safe_marl.envs.geometry.ArenaGeometry` and rival actions in
            :func:`~safe_marl.contract.rival_index` order (columns ``2 j + d`` for rival slot ``j``, axis ``d``).
    """
    *batch, n, _ = positions.shape
    dev, dtype = positions.device, positions.dtype
    k = 4 + 2 * (n - 1)
    eye = torch.eye(2, device=dev, dtype=dtype)
    g = positions.new_zeros(*batch, n, k, 2)
    g[..., :2, :] = -dt * eye
    g[..., 2:4, :] = dt * eye
    g_rival = positions.new_zeros(*batch, n, k, 2 * (n - 1))
    if n == 1:
        return g, g_rival
    rivals = rival_index(n, dev)  # (N, N-1)
    delta = positions.unsqueeze(-2) - positions[..., rivals, :]  # (*batch, N, N-1, 2): x_i - x_r
    # sign(0): +1 for the lower-indexed agent of the pair, -1 for the other, so a tie still separates them.
    tie = torch.where(torch.arange(n, device=dev).view(n, 1) < rivals, 1.0, -1.0).to(dtype).unsqueeze(-1)
    sign = torch.where(delta == 0, tie, torch.sign(delta))  # (*batch, N, N-1, 2)
    own = (-dt * sign).unsqueeze(-1) * eye  # (*batch, N, N-1, 2, 2): row d -> own action axis d
    g[..., 4:, :] = own.flatten(-3, -2)
    # Separation row (slot j, axis d) depends on rival slot j's action along d only: a block diagonal in j.
    rival_block = torch.diag_embed((dt * sign).flatten(-2))  # (*batch, N, 2 (N-1), 2 (N-1))
    g_rival[..., 4:, :] = rival_block
    return g, g_rival


class AnalyticSignalModel(LinearSignalModel):
    """A drop-in for :class:`~safe_marl.safety.model.ConstraintModel` that returns the exact gradients.

    It has no parameters and needs no pre-training; ``kind`` decides which terms a layer sees, as for the
    learned models: ``rasm`` and ``rsgsm`` get ``g`` only (their layers ignore the rivals' actions), ``rgsm``
    (and the joint projection) also ``g^R``.

    Args:
        kind: ``"rasm"``, ``"rsgsm"`` or ``"rgsm"``.
        n_agents: ``N``.
        dt: the arena's integration step.

    Raises:
        ValueError: an unknown ``kind``.
    """

    def __init__(self, kind: str, n_agents: int, dt: float):
        super().__init__()
        if kind not in MODELS:
            raise ValueError(f"unknown safety model {kind!r}; allowed: {', '.join(map(repr, MODELS))}")
        self.kind, self.n_agents, self.dt = kind, n_agents, float(dt)
        self.n_signals = 4 + 2 * (n_agents - 1)
        self.rival_dim = ARENA_ACTION * (n_agents - 1) if kind == "rgsm" else 0
        self.register_buffer("rivals", rival_index(n_agents), persistent=False)

    def forward(self, state: Tensor) -> tuple[Tensor, Tensor | None]:
        """The arena's exact signal gradients at ``state``.

        Args:
            state: all agents' states ``(*batch, N, 4)``; only the positions ``state[..., :2]`` are used.

        Returns:
            ``g`` ``(*batch, N, K, 2)`` and, for ``rgsm`` with rivals, ``g^R`` ``(*batch, N, K, 2 (N - 1))``, else
                ``None``.

        Raises:
            ValueError: ``state`` is not ``(*batch, N, 4)``.
        """
        if state.shape[-2:] != (self.n_agents, ARENA_STATE):
            raise ValueError(f"states must have shape (*batch, {self.n_agents}, {ARENA_STATE}), got {tuple(state.shape)}")
        g, g_rival = exact_signal_gradients(state[..., :2], self.dt)
        return g, (g_rival if self.uses_rival_actions else None)

    def config(self) -> dict:
        """What a checkpoint must match (the analytic model has no weights; recorded for resume checks).

        Returns:
            ``{"kind", "n_agents", "n_signals", "signal_model": "analytic"}``.
        """
        return {"kind": self.kind, "n_agents": self.n_agents, "n_signals": self.n_signals, "signal_model": "analytic"}

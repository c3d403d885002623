"""Batched arena maths shared by both backends: signals, cost, reward, failures, spawns, observations.

Every method takes a leading batch dimension ``B`` (number of envs) and works on any device; nothing here
loops over envs or agents in Python. Per-agent quantities with tiny trailing dimensions (2 coordinates, K
signals) are slow to broadcast and reduce element-wise on the CPU, so the linear parts are precomputed as
small matrices applied with one matmul each (observations too: a 0/1 selection matrix gathers them exactly,
since every output is one input times 1 plus exact zeros).
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.contract import rival_index
from safe_marl.envs.params import ARENA, SPAWN_MARGIN, ArenaParams


class ArenaGeometry:
    """Precomputed maps from agent positions to every per-agent quantity of the arena.

    Signal order per agent (K = 4 + 2 (N - 1)): ``low - x, low - y, x - high, y - high`` (safe box), then for
    each rival ``r`` in :func:`rival_index` order ``sep - |x - x_r|, sep - |y - y_r|``.

    Args:
        params: arena parameters.
        device: device of the precomputed tensors (the env's).
    """

    def __init__(self, params: ArenaParams, device: torch.device | str = "cpu"):
        self.params = params
        n, k = params.n_agents, params.n_signals
        low, high = params.safe_box
        rivals = rival_index(n)
        # signals = min([x, 1] @ M, [x, 1] @ M'): box columns are equal in both maps, separation columns hold
        # sep - d and sep + d, whose minimum is sep - |d|. 4N more columns hold 0 - x[d] and x[d] - 1, positive
        # exactly when a centre is outside the arena, so one pass yields signals and boundary failures.
        lo, hi = ARENA
        lin = torch.zeros(2 * n + 1, 2, n * k + 4 * n, dtype=torch.float64)
        one = 2 * n  # row of the constant 1
        for i in range(n):
            col = i * k
            for d in range(2):
                lin[2 * i + d, :, col + d] = -1.0
                lin[one, :, col + d] = low
                lin[2 * i + d, :, col + 2 + d] = 1.0
                lin[one, :, col + 2 + d] = -high
                lin[2 * i + d, :, n * k + 2 * i + d] = -1.0
                lin[one, :, n * k + 2 * i + d] = lo
                lin[2 * i + d, :, n * k + 2 * n + 2 * i + d] = 1.0
                lin[one, :, n * k + 2 * n + 2 * i + d] = -hi
            for j, r in enumerate(rivals[i].tolist()):
                for d in range(2):
                    c = col + 4 + 2 * j + d
                    lin[2 * i + d, 0, c], lin[2 * r + d, 0, c] = -1.0, 1.0
                    lin[2 * i + d, 1, c], lin[2 * r + d, 1, c] = 1.0, -1.0
                    lin[one, :, c] = params.separation
        # Counts of positive columns: each agent's K signals, then all boundary columns: (N K + 4N, N + 1).
        self._count_map = torch.block_diag(*[torch.ones(k, 1)] * n, torch.ones(4 * n, 1)).to(device)
        self._count_map_t = self._count_map.t().contiguous()
        # Pairwise per-axis differences x_i - x_r for every (agent, rival) slot: (2N, 2 N (N-1)).
        diff = torch.zeros(2 * n, n, max(n - 1, 0), 2)
        for i in range(n):
            for j, r in enumerate(rivals[i].tolist()):
                for d in range(2):
                    diff[2 * i + d, i, j, d], diff[2 * r + d, i, j, d] = 1.0, -1.0
        self._diff_map = diff.flatten(1).to(device)
        # Observation row of agent i from the flat [x (2N) | v (2N) | seen target (2N)] vector.
        own = lambda i, base: [base + 2 * i, base + 2 * i + 1]  # noqa: E731
        seen = (lambda i: own(i, 0) + own(i, 2 * n)) if params.observe_velocity else (lambda i: own(i, 0))  # noqa: E731
        obs_cols, state_cols = [], []
        for i in range(n):
            obs_cols += seen(i)
            for r in rivals[i].tolist():
                obs_cols += seen(r)
            obs_cols += own(i, 4 * n)
            state_cols += own(i, 0) + own(i, 2 * n)
        select = lambda cols: torch.eye(6 * n)[:, cols]  # noqa: E731
        # One map for everything a step reports, applied to [x (2N) | 1 | v (2N) | seen target (2N)]: the signal
        # columns of both maps (on the rows of x and 1, which come first, so each column sums the same terms in
        # the same order as on [x, 1] alone: bitwise the same), then the observation and state selections.
        width = lin.shape[2]
        fused = torch.zeros(6 * n + 1, 2 * width + len(obs_cols) + len(state_cols), dtype=torch.float32)
        fused[: 2 * n + 1, :width], fused[: 2 * n + 1, width: 2 * width] = lin[:, 0], lin[:, 1]
        data_rows = [*range(2 * n), *range(2 * n + 1, 6 * n + 1)]  # the rows of x, v and seen (row 2N holds the 1)
        fused[data_rows, 2 * width:] = torch.cat((select(obs_cols), select(state_cols)), 1)
        self._fused_map = fused.to(device)
        self._widths = (width, width, len(obs_cols), len(state_cols))
        # A Python number in an op is wrapped into a new tensor on every call (scripts/bench_micro.py); a 0-dim
        # float32 tensor is the same operand (the kernels read either as one float32 scalar), made once.
        self._one, self._ten, self._zero = (torch.tensor(v, device=device) for v in (1.0, 10.0, 0.0))
        self._ones_column: dict[int, Tensor] = {}  # (B, 1) ones per batch size, the constant column of measure

    def measure(self, pos: Tensor, vel: Tensor, target_seen: Tensor) -> tuple[Tensor, ...]:
        """Everything a state yields, in one matmul: signals, cost, boundary failure, observations and states.

        Args:
            pos, vel, target_seen: agent centres, velocities and the target as each agent sees it, ``(B, N, 2)``.

        Returns:
            signals ``c_k(s)`` ``(B, N, K)``; cost, the number of violated signals (``c_k > 0``) per agent,
            ``(B, N, 1)`` float; whether any centre left ``[0, 1]^2``, ``(B,)`` bool; observations
            ``(x_i, v_i, (x_r, v_r) for each rival, noisy x_T)`` ``(B, N, obs_dim)`` (``(x_i, x_r for each rival,
            noisy x_T)`` with ``observe_velocity=False``) and states ``(x_i, v_i)`` ``(B, N, 4)``. Observations and
            states are views of one product (row stride wider than a row).
        """
        b, n, _ = pos.shape
        k = self.params.n_signals
        ones = self._ones_column.get(b)
        if ones is None or ones.dtype != pos.dtype or ones.device != pos.device:
            ones = self._ones_column[b] = pos.new_ones(b, 1)
        flat = torch.cat((pos.reshape(b, 2 * n), ones, vel.reshape(b, 2 * n), target_seen.reshape(b, 2 * n)), dim=1)
        low, high, obs, state = (flat @ self._fused_map).split_with_sizes(self._widths, dim=1)
        columns = torch.minimum(low, high)  # (B, N K + 4N)
        positive = torch.sign(columns).clamp_min_(0.0)
        # (B, N + 1) counts of 0/1 terms, exact in any order; from 256 rows the transposed product is faster (the
        # skinny (B, N K + 4N) @ (N K + 4N, N + 1) product is slow in MKL: scripts/bench_micro.py)
        counts = positive @ self._count_map if b < 256 else (self._count_map_t @ positive.t()).t()
        return (columns[:, : n * k].view(b, n, k), counts[:, :n].unsqueeze(-1), counts[:, n] > self._zero,
                obs.view(b, n, -1), state.view(b, n, 4))

    def signals(self, pos: Tensor) -> Tensor:
        """Safety signals ``c_k(s) <= 0``: positions ``(B, N, 2)`` -> ``(B, N, K)``."""
        return self.measure(pos, torch.zeros_like(pos), torch.zeros_like(pos))[0]

    def reward(self, pos: Tensor, target: Tensor) -> Tensor:
        """Thesis reward ``max(1 - 10 ||x_i - x_T||^2, 0)``: ``(B, N, 2)``, target ``(B, N, 2)`` -> ``(B, N, 1)``."""
        # the sum of the two squares, in one call (bitwise the sum of the two slices)
        return (self._one - (pos - target).square_().sum(-1, keepdim=True) * self._ten).clamp_min_(0.0)

    def overlapping(self, pos: Tensor) -> Tensor:
        """Whether two axis-aligned cubes of side ``agent_size`` overlap: ``(B, N, 2)`` -> ``(B,)`` bool."""
        b, n, _ = pos.shape
        if n < 2:
            return torch.zeros(b, dtype=torch.bool, device=pos.device)
        gap = (pos.reshape(b, 2 * n) @ self._diff_map).abs_().view(b, -1, 2)
        return gap.amax(-1).amin(-1) < self.params.agent_size


def sample_spawn(num_envs: int, params: ArenaParams, generator: torch.Generator, device: torch.device,
                 rows: Tensor | None = None) -> Tensor:
    """Agent spawns in the safe box: separated (``spawn="separated"``) or independent uniform (``"uniform"``).

    ``"uniform"`` draws every centre uniformly in the safe box, independently (agents may overlap and start on
    the wrong side of a constraint). ``"separated"`` has a bounded cost (no rejection sampling): per axis, sorted
    uniforms ``u_(1) <= ... <= u_(N)`` on ``[0, span]`` become slots ``low + m + u_(k) + (k - 1)(sep + m)``
    (pairwise more than ``sep`` apart, uniform over ordered configurations), then a random permutation per env
    and axis assigns slots to agents. The x and y orders are drawn independently, so every pair is separated on
    both axes, as the separation signals require.

    ``rows`` ``(R,)`` long: only these envs' spawns are returned. The uniforms are still drawn for all
    ``num_envs`` envs (the generator advances as without ``rows``, and each env's spawn is the same), but the sorts
    and the arithmetic run on the ``R`` rows only: for thousands of envs they cost several times the draws.

    Returns:
        ``(num_envs, N, 2)``, or ``(R, N, 2)`` with ``rows``.
    """
    n = params.n_agents
    low, high = params.safe_box
    pick = (lambda x: x) if rows is None else (lambda x: x.index_select(0, rows))  # noqa: E731
    if params.spawn == "uniform":
        return low + (high - low) * pick(torch.rand(num_envs, n, 2, generator=generator, device=device))
    step = params.separation + SPAWN_MARGIN
    span = (high - low - 2 * SPAWN_MARGIN) - (n - 1) * step
    u = pick(torch.rand(num_envs, n, 2, generator=generator, device=device)).sort(dim=1).values
    slots = (low + SPAWN_MARGIN) + span * u + step * torch.arange(n, device=device, dtype=u.dtype).view(1, n, 1)
    order = pick(torch.rand(num_envs, n, 2, generator=generator, device=device)).argsort(dim=1)
    return slots.gather(1, order)


def sample_target(num_envs: int, params: ArenaParams, generator: torch.Generator, device: torch.device,
                  rows: Tensor | None = None) -> Tensor:
    """Uniform target positions in the target box: ``(num_envs, 2)``, or ``(R, 2)`` for ``rows`` ``(R,)`` (drawn
    for all envs, as :func:`sample_spawn`)."""
    low, high = params.target_box
    u = torch.rand(num_envs, 2, generator=generator, device=device)
    return low + (high - low) * (u if rows is None else u.index_select(0, rows))

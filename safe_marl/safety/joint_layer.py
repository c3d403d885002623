"""The joint safety layer: one projection of all agents' proposed actions at once (:mod:`safe_marl.safety.joint`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn

from safe_marl.contract import rival_index
from safe_marl.safety.analytic import AnalyticSignalModel
from safe_marl.safety.joint import HARD_WEIGHT, SOFT_WEIGHT, joint_projection_batch_last
from safe_marl.safety.layer import SafetyLayer, check_inputs
from safe_marl.safety.tensors import action_bounds

AGENTS = "agents"
N_BOX = 4  # the first four signals of every agent are its safe-box rows


class JointSafetyLayer(TensorDictModuleBase):
    """Correct all agents' proposals together: the nearest joint action that the signal model predicts safe.

    With ``g, g^R = model(s)`` (a rival-gnostic model: ``rgsm``'s heads, or the analytic model) and the observed
    signals ``c(s)``, every agent's every signal is a row in the joint action ``a = (a_1, ..., a_N)``:

        c_{i,k}(s) + g_{i,k}^T a_i + g^R_{i,k}^T a^R_i <= 0

    and the layer solves ``min sum_i ||a_i - mu_i||^2 / 2`` over these rows and ``low <= a <= high``
    (:func:`~safe_marl.safety.joint.joint_projection`, on rows built batch-last). A pair's separation signal is a
    row of both agents; with ``dedupe`` (exact for the analytic model, whose two copies are the same row) only the
    copy of the lower-indexed agent is kept. Where the rows admit no action, the soft problem is solved: the box
    rows (hard failures) weigh ``hard_weight``, the separation rows ``soft_weight``; such envs are counted as
    infeasible.

    Reads and writes the keys of :class:`~safe_marl.safety.layer.SafetyLayer`: ``("agents", "action")``
    ``(*B, N, A)`` (corrected; the arena: ``A = 2``), ``("agents", "action_proposed")``, and
    ``("agents", "safety", ...)``: ``multiplier`` ``(*B, N, K)`` (each row's multiplier, shared by both copies of a
    deduplicated row), ``correction`` ``||a*_i - mu_i||`` ``(*B, N, 1)`` and ``infeasible`` ``(*B, N, 1)`` (the
    env's, per agent).

    Args:
        model: a signal model whose forward returns ``g`` ``(*B, N, K, A)`` and ``g^R`` ``(*B, N, K, A (N - 1))``
            (``None`` only for one agent).
        low, high: action bounds: floats (every dim), or ``(A,)`` per dim.
        hard: ``(K,)`` flags of the rows kept first (the env's ``safety_metadata.hard``: the arena's four
            safe-box rows); default: none.
        dedupe: keep one copy of each pair's separation rows (use only when both copies are equal).
        hard_weight, soft_weight: soft-problem weights of the box and the separation rows.
        margin: every row is tightened to ``<= -margin``, so that the float32 rounding of the executed step
            (about 1e-8) does not leave a signal the model predicts at 0 slightly positive.

    Raises:
        ValueError: a model that gives no rival gradients for ``N > 1`` (``rasm``, ``rsgsm``); non-finite bounds
            or ``low > high``; a negative ``margin``; ``hard`` of another length than ``K``.
    """

    solver = "joint"
    iterations = 1

    def __init__(
        self,
        model: nn.Module,
        low: float = -1.0,
        high: float = 1.0,
        dedupe: bool = False,
        hard: Sequence[bool] = (),
        hard_weight: float = HARD_WEIGHT,
        soft_weight: float = SOFT_WEIGHT,
        margin: float = 1e-6,
    ):
        super().__init__()
        n = model.n_agents
        if n > 1 and not model.uses_rival_actions:
            raise ValueError(f"the joint layer needs a rival-gnostic model (kind 'rgsm'), got {model.kind!r}")
        self.model = model
        low, high = action_bounds(low, high)
        if isinstance(low, Tensor):  # per-dim (A,): the solver's batch-last rows (N A, 1), agent-major
            self.register_buffer("low", low.double().repeat(n).view(-1, 1), persistent=False)
            self.register_buffer("high", high.double().repeat(n).view(-1, 1), persistent=False)
        else:
            self.low, self.high = low, high
        self.hard_weight, self.soft_weight, self.margin = float(hard_weight), float(soft_weight), float(margin)
        if not self.margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}")
        k = model.n_signals
        rivals = rival_index(n)
        # slot[i, j]: where agent j's action sits in agent i's [own, rivals...] gradient columns
        slot = torch.zeros(n, n, dtype=torch.long)
        for i in range(n):
            for s, r in enumerate(rivals[i].tolist(), start=1):
                slot[i, r] = s
        self.register_buffer("slot", slot.view(n, 1, n, 1), persistent=False)
        # rows kept, and for every (agent, signal) the kept row holding it
        keep, row_of = [], torch.empty(n * k, dtype=torch.long)
        first = {}
        for i in range(n):
            for s in range(k):
                if s >= N_BOX and dedupe:
                    r, d = rivals[i, (s - N_BOX) // 2].item(), (s - N_BOX) % 2
                    pair = (min(i, r), max(i, r), d)
                    if pair in first:
                        row_of[i * k + s] = first[pair]
                        continue
                    first[pair] = len(keep)
                row_of[i * k + s] = len(keep)
                keep.append(i * k + s)
        self.register_buffer("keep", torch.tensor(keep, dtype=torch.long), persistent=False)
        self.register_buffer("row_of", row_of, persistent=False)
        hard = torch.tensor(list(hard) if len(hard) else [False] * k, dtype=torch.bool)
        if hard.shape != (k,):
            raise ValueError(f"hard must hold one flag per signal (K={k}), got {len(hard)}")
        self.register_buffer("priority", hard[self.keep % k], persistent=False)
        if isinstance(model, AnalyticSignalModel):  # the arena's layout: box rows, then x/y rows per rival
            # The analytic model's rows in closed form: a fixed +-dt pattern, times sign(x_i[d] - x_r[d]) on the
            # separation rows (sign(0) as in exact_signal_gradients); skips building the (N K, 2N) gradients.
            agent, sig = self.keep // k, self.keep % k
            sep = sig >= N_BOX
            rival = rivals[agent, ((sig - N_BOX) // 2).clamp_min(0)] if n > 1 else agent
            axis = torch.where(sep, (sig - N_BOX) % 2, sig % 2)
            pattern = torch.zeros(len(keep), 2 * n, dtype=torch.float64)
            rows = torch.arange(len(keep))
            pattern[rows, 2 * agent + axis] = torch.where(sep | (sig < 2), -1.0, 1.0).double()
            pattern[rows[sep], (2 * rival + axis)[sep]] = 1.0
            pattern = pattern * float(model.dt)
            self.register_buffer("pattern", pattern, persistent=False)  # float64: cast to the states' dtype
            self.register_buffer("sep_rows", rows[sep], persistent=False)
            # rows of the states transposed to (N * 4, P): agent j's axis d at 4 j + d
            self.register_buffer("sep_own", (4 * agent + axis)[sep], persistent=False)
            self.register_buffer("sep_rival", (4 * rival + axis)[sep], persistent=False)
            self.register_buffer("sep_tie", torch.where(agent < rival, 1.0, -1.0)[sep], persistent=False)
        self.in_keys = [(AGENTS, "action"), (AGENTS, "state"), (AGENTS, "constraint")]
        self.out_keys = [
            (AGENTS, "action"), (AGENTS, "action_proposed"),
            (AGENTS, "safety", "multiplier"), (AGENTS, "safety", "correction"), (AGENTS, "safety", "infeasible"),
        ]

    def rows(self, g: Tensor, g_rival: Tensor | None, constraint: Tensor) -> tuple[Tensor, Tensor]:
        """Joint rows ``G`` and ``c`` from per-agent gradients and signals, batch-first.

        Row ``(i, k)`` holds agent ``i``'s own gradient in its own columns and ``g^R`` in its rivals'; the joint
        action is agent-major (agent ``j``'s dims at ``j A .. j A + A - 1``). Only the kept rows are returned
        (``m = N K``, fewer with ``dedupe``).

        Args:
            g: own-action gradients ``(*B, N, K, A)``.
            g_rival: rival-action gradients ``(*B, N, K, A (N - 1))`` in rival order, or ``None`` (one agent).
            constraint: the observed signals ``(*B, N, K)``.

        Returns:
            ``(G, c)``: ``G`` ``(*B, m, N A)`` and ``c`` ``(*B, m)``.
        """
        *batch, n, k, d = g.shape
        cols = g.unsqueeze(-2)
        if g_rival is not None:
            cols = torch.cat((cols, g_rival.reshape(*batch, n, k, n - 1, d)), dim=-2)  # (*B, N, K, N slots, 2)
        full = cols.gather(-2, self.slot.expand(*batch, n, k, n, d))  # slots -> agents
        big = full.reshape(*batch, n * k, n * d).index_select(-2, self.keep)
        return big, constraint.reshape(*batch, n * k).index_select(-1, self.keep)

    def analytic_rows(self, state: Tensor, constraint: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`rows` of the analytic model straight from the positions ``state[..., :2]``, batch-last.

        Every row is the fixed ``±dt`` pattern of the arena's layout (box rows, then ``x``/``y`` rows per rival),
        times ``sign(x_i[d] - x_r[d])`` on the separation rows; the ``(N K, 2N)`` gradients are never built.
        Only for an :class:`~safe_marl.safety.analytic.AnalyticSignalModel` layer (the buffers it reads are built
        for that model only).

        Args:
            state: the arena's states ``(*B, N, 4)``, rows ``(x, v)``.
            constraint: the observed signals ``(*B, N, K)``.

        Returns:
            ``(G, c)``: ``G`` ``(m, 2N, P)`` and ``c`` ``(m, P)``, with ``P = prod(*B)`` problems along the last dim.
        """
        flat = state.reshape(-1, state.shape[-2] * state.shape[-1]).T  # (4N, P), agent j's axis d at 4 j + d
        delta = flat.index_select(0, self.sep_own) - flat.index_select(0, self.sep_rival)  # (S, P)
        sign = torch.where(delta == 0, self.sep_tie.unsqueeze(-1), torch.sign(delta))
        m, p = self.keep.numel(), delta.shape[-1]
        # every row is the fixed +-dt pattern, times its sign on the separation rows: one multiply along P
        scale = torch.ones(m, p, dtype=sign.dtype, device=sign.device)
        scale.index_copy_(0, self.sep_rows, sign)
        big = self.pattern.to(sign.dtype).unsqueeze(-1) * scale.unsqueeze(1)  # (m, 2N, P)
        c = constraint.reshape(p, -1).T.index_select(0, self.keep)  # (m, P)
        return big, c

    def correct(self, mu: Tensor, state: Tensor, constraint: Tensor, check: bool = True, multipliers: bool = True
                ) -> tuple[Tensor, Tensor, Tensor]:
        """The batched correction behind :meth:`forward`.

        Args:
            mu: the proposed actions ``(*B, N, A)``.
            state: the agents' states ``(*B, N, S)``, what the model reads (the analytic model: the arena's
                ``(*B, N, 4)``).
            constraint: the observed signals ``c(s)`` ``(*B, N, K)``.
            check: raise on non-finite inputs (``False``: as :meth:`SafetyLayer.correct`).
            multipliers: accepted for :meth:`SafetyLayer.correct`'s signature; the joint solver's multipliers
                come with its solution, so they are returned either way.

        Returns:
            ``(action, multiplier, infeasible)``: the corrected actions ``(*B, N, A)`` inside the bounds, each
                row's multiplier ``(*B, N, K)`` (both copies of a deduplicated row get the kept one's), and ``(*B, N)``
                bool, the same for every agent of an env: the hard problem had no solution and the soft one was
                returned.

        Raises:
            ValueError: with ``check``, a non-finite ``mu``, ``state`` or ``constraint`` (or, from the learned
                model, non-finite rows or states of another shape).
        """
        if check:
            check_inputs(mu, state, constraint)
        with torch.no_grad():
            analytic = isinstance(self.model, AnalyticSignalModel)
            if analytic:
                big, c = self.analytic_rows(state, constraint)
            else:
                big, c = self.rows(*self.model(state), constraint)
                big, c = big.reshape(-1, *big.shape[-2:]).permute(1, 2, 0), c.reshape(-1, c.shape[-1]).T
            mu_t = mu.reshape(-1, mu.shape[-2] * mu.shape[-1]).T.contiguous()  # (2N, P)
            out = joint_projection_batch_last(  # the analytic rows are finite where the checked states are
                mu_t, big.contiguous(), (c + self.margin).contiguous(), self.priority, self.low, self.high,
                self.hard_weight, self.soft_weight, check=check and not analytic,
            )
        multiplier = out.multiplier.index_select(0, self.row_of).T.reshape(constraint.shape)
        infeasible = (~out.feasible).view(*mu.shape[:-2], 1).expand(*mu.shape[:-1])
        return out.action.T.reshape(mu.shape), multiplier, infeasible

    # the same keys as the per-agent layer: the corrected action, the proposal and the safety diagnostics
    forward = SafetyLayer.forward

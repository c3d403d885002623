"""One projection of all agents' actions at once: a batched QP over the joint action, with a soft fallback.

With the joint action ``a`` ``(*batch, n)`` (``n = 2N``), rows ``r_k(a) = c_k + G_k a`` ``(*batch, m)`` and bounds
``low <= a <= high``, the **hard problem** is

    a* = argmin_a ||a - mu||^2 / 2   s.t.   r_k(a) <= 0 (k = 1..m),   low <= a <= high.

When it is infeasible, the **soft problem** (always feasible, strictly convex, a unique solution) is solved instead:

    a_soft = argmin_{low <= a <= high} ||a - mu||^2 / 2 + sum_k (w_k / 2) (max(0, r_k(a)) / |G_k|)^2

with ``w_k = hard_weight`` for the priority rows (the box signals, whose violation is a hard failure) and
``soft_weight`` for the others (``hard_weight / soft_weight = 1e4``: the box rows win any conflict). Dividing by
``|G_k|`` measures a violation as the action distance to the row's plane, so weights mean the same for every row.
The bounds stay hard in both problems, so the result is always executable as it is.

Tolerances are in the same units: a row is met where ``r_k(a) / |G_k| <= tol (1 + |c_k| / |G_k|)``, so scaling a
row by any positive factor changes nothing. A row whose value changes over the box by at most ``1e-9 |c_k|``
(``|G_k| max|a| <= 1e-9 |c_k|``, e.g. ``G_k = 0``) cannot be acted on: no action moves it, so it is left out of
both problems, and the problem is reported infeasible if it is violated (``c_k > 0``). The action is then what
the other rows give: their hard projection where they admit one, else their soft solution. That is the right
answer, not the soft problem over all rows: the left-out row adds a constant to the soft objective, so the soft
problem over the others is all that remains, and where they are feasible their hard projection meets every row
that any action can meet, while the soft solution would trade them against ``mu`` for nothing.

Method, batched over ``*batch`` with no loop over it:

1. ``clip(mu)`` settles every problem it satisfies (it is then the projection).
2. Guessed active sets: the rows ``clip(mu)`` violates and the bounds ``mu`` crosses are held as equalities and
   the projection onto them solved; for up to three rounds, rows and bounds the last projection violates are
   then added and those whose multiplier came out negative let go (a primal-dual active-set step). A guess is
   kept only if it meets the hard KKT conditions (primal feasible, multipliers >= 0) within ``tol``, so it is
   then ``a*`` exactly. Most problems end here.
3. The rest: the soft problem is minimised by projected Newton (Bertsekas 1982) with a batched Armijo search
   along the projection arc, with the weights raised in stages (continuation), at most 200 iterations a stage;
   the objective is piecewise quadratic, so Newton normally ends on its exact minimiser ``a_soft``. On rare
   ill-conditioned learned-like rows it crawls (one problem of the slow reference test needs ~200 iterations);
   where it stops short on a feasible problem, step 4 still finds ``a*``.
4. Polish: the rows violated at ``a_soft`` and the bounds it touches are the active set of the hard problem; its
   projection is kept if it meets the hard KKT conditions. Failing that, guesses as in step 2 start from that
   set, and last the dual active-set method of Goldfarb and Idnani (finite, one projection per change of the
   active set, at most ``4 (m + n)``). Where none meets the KKT conditions the problem is reported infeasible
   and ``a_soft`` is returned.

With the analytic signal model (:mod:`safe_marl.safety.analytic`) the rows are exact only for actions inside the
bounds (the env clips), which is why the bounds are hard constraints here and every returned action lies inside
them. Tested against OSQP on the same problems (``tests/test_joint.py``).

All maths after the screen runs in float64 (the weights make the Newton systems ill-conditioned in float32).
Everything, the screen included, runs batch-last (problems along the last dim, see
:mod:`~safe_marl.safety._joint_active_set`):
:func:`joint_projection` transposes its batch-first arguments for :func:`joint_projection_batch_last`, which a
caller that builds its rows batch-last (the joint layer) calls directly. Each projection solves only its held rows'
Gram block, in closed form for one or two rows (most problems), by LU for more. On these small tensors an op costs
a few microseconds whatever its size, so the steps avoid Python numbers as operands and bool -> float casts
(:func:`~safe_marl.safety.tensors.scalar_like`, ``torch.where``).

The steps live in package-private modules: the guessed active sets and their projections in
:mod:`~safe_marl.safety._joint_active_set`, projected Newton on the soft problem in
:mod:`~safe_marl.safety._joint_soft`, and the dual active-set method in :mod:`~safe_marl.safety._joint_dual`;
this module checks the inputs, screens, normalises the rows and calls the steps in turn.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.safety._joint_active_set import _cols, _guess, _rows_at
from safe_marl.safety._joint_dual import _dual_active_set
from safe_marl.safety._joint_soft import _soft_newton
from safe_marl.safety.tensors import NULL_ROW, scalar_like
from safe_marl.validation import all_finite

HARD_WEIGHT = 1e8
SOFT_WEIGHT = 1e4


class JointProjection(NamedTuple):
    """Result of :func:`joint_projection`."""

    action: Tensor  # (*batch, n)
    multiplier: Tensor  # (*batch, m): hard-KKT multipliers, or w_k max(0, r_k) / |G_k|^2 where infeasible
    feasible: Tensor  # (*batch,) bool


class _Unsettled(NamedTuple):
    """The problems the screen left (``P'`` of them), batch-last float64, rows normalised to ``|G_k| = 1``."""

    mu: Tensor  # (n, P')
    g: Tensor  # (m, n, P'): G_k / |G_k|, 0 on rows that cannot be acted on
    c: Tensor  # (m, P'): c_k / |G_k|, -1 on rows that cannot be acted on (never active)
    lo: Tensor  # (n, 1) or (n, P')
    hi: Tensor  # (n, 1) or (n, P')
    inv: Tensor  # (m, P'): 1 / |G_k|, 0 on rows that cannot be acted on (takes multipliers back to the rows' scale)
    blocked: Tensor  # (P',) bool: a row that cannot be acted on is violated, so no action is feasible


def _bound_columns(value: float | Tensor, n: int, p: int, device: torch.device, name: str) -> Tensor:
    """Checked batch-last float64 bounds from a number (``(n, 1)``) or a batch-last tensor ``(n, 1)`` / ``(n, P)``."""
    if isinstance(value, (int, float)):  # the common case, checked in Python: no tensor ops
        if not math.isfinite(value):
            raise ValueError(f"non-finite values in {name}")
        return torch.full((n, 1), float(value), dtype=torch.float64, device=device)
    if value.shape not in ((n, 1), (n, p)):
        raise ValueError(f"{name} of shape {tuple(value.shape)}: expected ({n}, 1) or ({n}, {p}) (batch-last)")
    if not torch.isfinite(value).all():
        raise ValueError(f"non-finite values in {name}")
    return value.to(device=device, dtype=torch.float64)


def _transposed_bounds(value: Tensor, n: int, batch: tuple[int, ...], device: torch.device, name: str) -> Tensor:
    """Batch-first bounds broadcastable to ``(*batch, n)`` laid out batch-last, ``(n, 1)`` or ``(n, P)`` (checked
    by :func:`_bound_columns`)."""
    b = torch.as_tensor(value, dtype=torch.float64, device=device)
    try:
        if b.dim() <= 1:
            return torch.broadcast_to(b, (n,)).reshape(n, 1)
        return torch.broadcast_to(b, (*batch, n)).reshape(-1, n).T.contiguous()
    except RuntimeError as err:
        raise ValueError(f"{name} of shape {tuple(b.shape)} does not broadcast to {(*batch, n)}") from err


@torch.no_grad()
def joint_projection(
    mu: Tensor,
    g: Tensor,
    c: Tensor,
    priority: Tensor | None = None,
    low: float | Tensor = -1.0,
    high: float | Tensor = 1.0,
    hard_weight: float = HARD_WEIGHT,
    soft_weight: float = SOFT_WEIGHT,
    tol: float = 1e-7,
    check: bool = True,
) -> JointProjection:
    """Nearest joint action meeting every row and the bounds, or the soft problem's solution (module docstring).

    Args:
        mu: proposed joint actions ``(*batch, n)``.
        g: row gradients ``(*batch, m, n)``.
        c: row values at ``a = 0`` ``(*batch, m)``.
        priority: ``(m,)`` bool, the rows whose violation is a hard failure (weighted ``hard_weight`` in the soft
            problem); ``None``: none.
        low, high: action bounds, floats or broadcastable to ``(*batch, n)``.
        hard_weight, soft_weight: soft-problem weights of the priority and the other rows.
        tol: relative tolerance of the hard KKT check.
        check: raise on non-finite ``mu``, ``g``, ``c`` (``False``: the caller has checked them).

    Returns:
        :class:`JointProjection`: ``action (*batch, n)``, ``multiplier (*batch, m)``, ``feasible (*batch,)``.
            The work runs batch-last (:func:`joint_projection_batch_last`); this wrapper transposes in and out.
    """
    if g.dim() < 2 or mu.shape != g.shape[:-2] + g.shape[-1:] or c.shape != g.shape[:-1]:
        raise ValueError(
            f"shape mismatch: mu {tuple(mu.shape)}, g {tuple(g.shape)}, c {tuple(c.shape)}; "
            "expected (*batch, n), (*batch, m, n), (*batch, m)"
        )
    batch, (m, n) = mu.shape[:-1], g.shape[-2:]
    p = math.prod(batch)
    if not isinstance(low, (int, float)):
        low = _transposed_bounds(low, n, tuple(batch), mu.device, "low")
    if not isinstance(high, (int, float)):
        high = _transposed_bounds(high, n, tuple(batch), mu.device, "high")
    out = joint_projection_batch_last(
        mu.reshape(p, n).T.contiguous(), g.reshape(p, m, n).permute(1, 2, 0).contiguous(),
        c.reshape(p, m).T.contiguous(), priority, low, high, hard_weight, soft_weight, tol, check)
    return JointProjection(out.action.T.reshape(mu.shape).to(mu.dtype), out.multiplier.T.reshape(c.shape).to(mu.dtype),
                           out.feasible.reshape(batch))


@torch.no_grad()
def joint_projection_batch_last(
    mu: Tensor,
    g: Tensor,
    c: Tensor,
    priority: Tensor | None = None,
    low: float | Tensor = -1.0,
    high: float | Tensor = 1.0,
    hard_weight: float = HARD_WEIGHT,
    soft_weight: float = SOFT_WEIGHT,
    tol: float = 1e-7,
    check: bool = True,
) -> JointProjection:
    """:func:`joint_projection` on problems laid out along the last dim: what a caller that builds its rows
    batch-last (the joint layer) passes without a transpose.

    Args:
        mu: ``(n, P)``; g: ``(m, n, P)``; c: ``(m, P)``, float32 or float64 (contiguous is fastest).
        priority, hard_weight, soft_weight, tol, check: as :func:`joint_projection`.
        low, high: floats, or batch-last float64 bounds ``(n, 1)`` / ``(n, P)``.

    Returns:
        :class:`JointProjection` batch-last: ``action (n, P)``, ``multiplier (m, P)``, ``feasible (P,)``.
    """
    _check_inputs(mu, g, c, hard_weight, soft_weight, check)
    (m, n), p = g.shape[:2], mu.shape[1]
    lo, hi = _bound_columns(low, n, p, mu.device, "low"), _bound_columns(high, n, p, mu.device, "high")
    if (low > high) if isinstance(low, (int, float)) and isinstance(high, (int, float)) else (lo > hi).any():
        raise ValueError("low must not exceed high")
    # Screen in the input precision: clip(mu) solves every problem it satisfies; float64 only for the rest.
    dtype = mu.dtype if mu.dtype in (torch.float32, torch.float64) else torch.float32
    mu, g, c = mu.to(dtype), g.to(dtype), c.to(dtype)
    action = torch.minimum(torch.maximum(mu, lo.to(dtype)), hi.to(dtype))
    multiplier = torch.zeros_like(c)
    feasible = torch.ones(p, dtype=torch.bool, device=mu.device)
    rows = _unmet(action, g, c, tol)
    if rows.numel():
        unsettled = _unsettled(mu, g, c, lo, hi, rows)
        w = _weights(m, priority, hard_weight, soft_weight, mu.device)
        hard, lam, solved = _hard_or_soft(unsettled, w, tol)
        action.index_copy_(1, rows, hard.to(dtype))
        multiplier.index_copy_(1, rows, (lam * unsettled.inv).to(dtype))  # back to the rows' own scale
        feasible.index_copy_(0, rows, solved & ~unsettled.blocked)
    return JointProjection(action, multiplier, feasible)


def _check_inputs(mu: Tensor, g: Tensor, c: Tensor, hard_weight: float, soft_weight: float, check: bool) -> None:
    """Raise ``ValueError`` on batch-last shapes that do not match (``mu (n, P)``, ``g (m, n, P)``, ``c (m, P)``),
    on non-finite entries (only if ``check``) and on weights outside ``0 < soft_weight <= hard_weight``."""
    if mu.dim() != 2 or g.dim() != 3 or g.shape[1:] != mu.shape or c.shape != (g.shape[0], mu.shape[1]):
        raise ValueError(
            f"shape mismatch: mu {tuple(mu.shape)}, g {tuple(g.shape)}, c {tuple(c.shape)}; "
            "expected (n, P), (m, n, P), (m, P)"
        )
    for name, x in (("mu", mu), ("g", g), ("c", c)) if check else ():
        if not all_finite(x):
            raise ValueError(f"non-finite values in {name}")
    if not 0 < soft_weight <= hard_weight:
        raise ValueError(f"need 0 < soft_weight <= hard_weight, got {soft_weight} and {hard_weight}")


def _unmet(action: Tensor, g: Tensor, c: Tensor, tol: float) -> Tensor:
    """Indices ``(P',)`` of the problems that the clipped proposal ``action (n, P)`` does not settle: some row of
    ``g (m, n, P)``, ``c (m, P)`` is violated there by more than ``tol`` (step 1, in the input precision)."""
    r, norm = c, None
    for j in range(g.shape[1]):  # each a contiguous (m, P) multiply-add
        r = torch.addcmul(r, g[:, j], action[j])
        norm = g[:, j].square() if norm is None else torch.addcmul(norm, g[:, j], g[:, j])
    # met within tol in action distance: r_k / |G_k| <= tol (1 + |c_k| / |G_k|), the same for a row at any scale
    # (a norm that underflows only makes the test stricter)
    return (r > (c.abs() + norm.sqrt_()).mul_(scalar_like(tol, c))).any(0).nonzero().squeeze(-1)


def _unsettled(mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, rows: Tensor) -> _Unsettled:
    """The problems ``rows (P',)`` of ``mu (n, P)``, ``g (m, n, P)``, ``c (m, P)`` and the bounds ``(n, 1)`` /
    ``(n, P)``, in float64 with every row divided by ``|G_k|`` (its values become signed action distances)."""
    last = lambda t: t.index_select(-1, rows).to(torch.float64)  # noqa: E731
    mu_t, c_t, g_t = last(mu), last(c), last(g)  # (n, P'), (m, P'), (m, n, P')
    norm = g_t.square().sum(1).sqrt_()  # (m, P')
    lo_t, hi_t = _cols(lo, rows), _cols(hi, rows)  # (n, 1) or (n, P')
    # a row can be acted on unless its value changes over the box by at most NULL_ROW |c_k|; each row is judged
    # on its own (not against the other rows), so scaling one row changes nothing
    reach = torch.maximum(lo_t.abs(), hi_t.abs()).square().sum(0).sqrt_()  # (1,) or (P'): max |a| in the box
    live = norm * reach > c_t.abs().mul_(scalar_like(NULL_ROW, norm))
    inv = torch.where(live, norm.reciprocal(), scalar_like(0.0, norm))
    gn, cn = g_t * inv.unsqueeze(1), torch.where(live, c_t * inv, scalar_like(-1.0, norm))
    return _Unsettled(mu_t, gn, cn, lo_t, hi_t, inv, ((~live) & (c_t > 0)).any(0))


def _weights(m: int, priority: Tensor | None, hard_weight: float, soft_weight: float, device: torch.device
             ) -> Tensor:
    """Soft-problem weights ``(m,)`` float64: ``hard_weight`` on the ``priority`` rows, ``soft_weight`` on the rest."""
    w = torch.full((m,), float(soft_weight), dtype=torch.float64, device=device)
    if priority is not None:
        if priority.shape != (m,):
            raise ValueError(f"priority must have shape ({m},), got {tuple(priority.shape)}")
        w = torch.where(priority.to(device), float(hard_weight), w)
    return w


def _hard_or_soft(rows: _Unsettled, w: Tensor, tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """Steps 2 to 4 on the screened problems ``rows``, with the soft weights ``w (m,)``.

    Returns ``(action (n, P'), multiplier (m, P'), solved (P',))`` on the normalised rows: a guessed active set's
    projection where one meets the hard KKT conditions, :func:`_soft_then_polish`'s answer for the others.
    """
    # Guessed active sets first (step 2); most problems settle in one or two cheap projections.
    hard, lam = torch.empty_like(rows.mu), torch.empty_like(rows.c)
    solved = _guess(rows.mu, rows.g, rows.c, rows.lo, rows.hi, tol, hard, lam)
    rest = (~solved).nonzero().squeeze(-1)
    if rest.numel():
        x, lam_x, ok = _soft_then_polish(*(_cols(t, rest) for t in (rows.mu, rows.g, rows.c, rows.lo, rows.hi)), w, tol)
        hard[:, rest], lam[:, rest], solved[rest] = x, lam_x, ok
    return hard, lam, solved


def _soft_then_polish(mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, w: Tensor, tol: float
                      ) -> tuple[Tensor, Tensor, Tensor]:
    """Steps 3 and 4 on normalised batch-last rows ``mu (n, P)``, ``g (m, n, P)``, ``c (m, P)``, bounds ``(n, 1)``
    / ``(n, P)``, weights ``w (m,)``.

    Returns ``(action (n, P), multiplier (m, P), ok (P,))``: the hard projection and its multipliers where the
    polish finds it (``ok``), else the soft solution and ``w_k max(0, r_k)``.
    """
    m, n = c.shape[0], mu.shape[0]
    first = lambda t: t.movedim(-1, 0).contiguous()  # noqa: E731  (Newton runs batch-first)
    soft = _soft_newton(first(mu), first(g), first(c), w.expand(mu.shape[1], m), first(lo), first(hi)).T.contiguous()
    # polish (step 4): guesses from the soft solution's active set, the first of them its projection
    x, lam = torch.empty_like(soft), torch.empty_like(c)
    ok = _guess(mu, g, c, lo, hi, tol, x, lam, start=soft)
    left = (~ok).nonzero().squeeze(-1)
    if left.numel():
        x3, l3, ok3 = _dual_active_set(*(_cols(t, left) for t in (mu, g, c, lo, hi)), tol, 4 * (m + n))
        x[:, left[ok3]], lam[:, left[ok3]], ok[left[ok3]] = x3[:, ok3], l3[:, ok3], True
    soft_lam = w.unsqueeze(1) * (c + _rows_at(g, soft)).clamp_min(0.0)
    return torch.where(ok, x, soft), torch.where(ok, lam, soft_lam), ok

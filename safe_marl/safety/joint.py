"""One projection of all agents' actions at once: a batched QP over the joint action, with a soft fallback.

With the joint action ``a`` ``(*batch, n)`` (``n = 2N``), rows ``r_k(a) = c_k + G_k a`` ``(*batch, m)`` and bounds
``low <= a <= high``, the **hard problem** is

    ``a* = argmin_a ||a - mu||^2 / 2   s.t.   r_k(a) <= 0 (k = 1..m),   low <= a <= high``.

When it is infeasible, the **soft problem** (always feasible, strictly convex, a unique solution) is solved instead:

    ``a_soft = argmin_{low <= a <= high} ||a - mu||^2 / 2 + sum_k (w_k / 2) (max(0, r_k(a)) / |G_k|)^2``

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
Everything, the screen included, runs batch-last (problems along the last dim, see ``_rows_at``):
:func:`joint_projection` transposes its batch-first arguments for :func:`joint_projection_batch_last`, which a
caller that builds its rows batch-last (the joint layer) calls directly. Each projection solves only its held rows'
Gram block, in closed form for one or two rows (most problems), by LU for more. On these small tensors an op costs
a few microseconds whatever its size, so the steps avoid Python numbers as operands and bool -> float casts
(:func:`~safe_marl.safety.projection.scalar_like`, ``torch.where``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.safety.projection import scalar_like
from safe_marl.validation import all_finite

HARD_WEIGHT = 1e8
SOFT_WEIGHT = 1e4
_STEPS = torch.tensor([2.0**-i for i in range(30)], dtype=torch.float64)  # Armijo step sizes, tried at once
_SIGMA = 1e-4  # Armijo's sufficient-decrease fraction
_NEWTON_ITERS = 200  # a stage ends early where Newton has converged; a few learned-like problems crawl to ~200
_CONTINUATION = (1e-6, 1e-4, 1e-2, 1.0)
_GUESSES = 3
_REG = 1e-11  # ridge on the polish Gram matrix: dependent active rows (three agents in a row) stay solvable
_NULL = 1e-9  # a row whose value changes over the box by at most this fraction of |c_k| cannot be acted on


class JointProjection(NamedTuple):
    """Result of :func:`joint_projection`."""

    action: Tensor  # (*batch, n)
    multiplier: Tensor  # (*batch, m): hard-KKT multipliers, or w_k max(0, r_k) / |G_k|^2 where infeasible
    feasible: Tensor  # (*batch,) bool


def _objective(a: Tensor, mu: Tensor, g: Tensor, c: Tensor, w: Tensor) -> Tensor:
    """Soft objective of candidates ``a (P, T, n)`` -> ``(P, T)`` (rows normalised, ``g (P, m, n)``)."""
    r = (c.unsqueeze(1) + a @ g.transpose(1, 2)).clamp_min(0.0)
    return 0.5 * ((a - mu.unsqueeze(1)).square().sum(-1) + (w.unsqueeze(1) * r.square()).sum(-1))


def _soft_newton(mu: Tensor, g: Tensor, c: Tensor, w: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """The soft problem's minimiser on flat float64 rows ``mu (P, n)``, ``g (P, m, n)`` (rows normalised).

    The weights rise from ``1e-6 w`` to ``w`` in factors of 100, each stage warm-started from the last: with the
    full weights at once, Newton steps from ``clip(mu)`` cross many kinks and Armijo crawls.
    """
    a = torch.minimum(torch.maximum(mu, lo), hi)
    for scale in _CONTINUATION:
        a = _newton(a, mu, g, c, w * scale, lo, hi)
    return a


def _newton(a: Tensor, mu: Tensor, g: Tensor, c: Tensor, w: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Projected Newton with a batched Armijo search along the projection arc, from ``a``."""
    p, n = mu.shape
    eye = torch.eye(n, dtype=mu.dtype, device=mu.device)
    steps = _STEPS.to(mu.device)
    a = a.clone()
    pending = torch.arange(p, device=mu.device)
    for _ in range(_NEWTON_ITERS):
        m_, g_, c_, w_, x = mu[pending], g[pending], c[pending], w[pending], a[pending]
        lo_, hi_ = (lo if lo.shape[0] == 1 else lo[pending]), (hi if hi.shape[0] == 1 else hi[pending])
        r = c_ + (g_ @ x.unsqueeze(-1)).squeeze(-1)
        wa = w_ * (r > 0)
        grad = x - m_ + (g_.transpose(1, 2) @ (wa * r).unsqueeze(-1)).squeeze(-1)
        # Bertsekas' eps-active bounds: near a bound with the gradient pushing out, a variable moves by -grad
        eps = (x - torch.minimum(torch.maximum(x - grad, lo_), hi_)).abs().amax(-1, keepdim=True).clamp_max(1e-3)
        fixed = ((x <= lo_ + eps) & (grad > 0)) | ((x >= hi_ - eps) & (grad < 0))
        free = (~fixed).to(mu.dtype)
        h = eye + (g_.transpose(1, 2) * wa.unsqueeze(1)) @ g_
        h = h * free.unsqueeze(-1) * free.unsqueeze(-2) + torch.diag_embed(1.0 - free)
        d = -torch.linalg.solve(h, (grad * free).unsqueeze(-1)).squeeze(-1) - grad * (1.0 - free)
        cand = x.unsqueeze(1) + steps.view(1, -1, 1) * d.unsqueeze(1)
        cand = torch.minimum(torch.maximum(cand, lo_.unsqueeze(1)), hi_.unsqueeze(1))
        f0 = _objective(x.unsqueeze(1), m_, g_, c_, w_)
        f = _objective(cand, m_, g_, c_, w_)
        moved = cand - x.unsqueeze(1)
        decrease = -(grad.unsqueeze(1) * moved).sum(-1)  # >= 0 along the projection arc of a descent direction
        ok = f0 - f >= _SIGMA * decrease - 1e-14 * (1.0 + f0.abs())
        first = torch.where(ok.any(-1), ok.float().argmax(-1), steps.numel() - 1)  # largest accepted step
        new = cand[torch.arange(x.shape[0], device=mu.device), first]
        a[pending] = new
        done = (new - x).abs().amax(-1) <= 1e-14 * (1.0 + x.abs().amax(-1))
        pending = pending[~done]
        if pending.numel() == 0:
            break
    return a


# The active-set steps run batch-last: ``mu (n, P)``, ``g (m, n, P)``, ``c (m, P)``, bounds ``(n, P)`` or
# ``(n, 1)``. Their tensors are small in m and n, and PyTorch's CPU kernels reduce and broadcast over a short
# inner dimension many times slower than over a long contiguous one (the problems), so this layout runs each op
# several times faster.


def _cols(t: Tensor, i: Tensor) -> Tensor:
    """The problems ``i`` of a batch-last tensor; bounds shared by every problem (``(n, 1)``) stay as they are."""
    return t if t.shape[-1] == 1 else t.index_select(-1, i)


def _rows_at(g: Tensor, x: Tensor) -> Tensor:
    """Row values ``G x`` for ``g (m, n, P)``, ``x (n, P)`` -> ``(m, P)``."""
    return (g * x).sum(1)


def _held_multipliers(gf: Tensor, cf: Tensor, mu_free: Tensor, act: Tensor) -> Tensor:
    """Multipliers ``lam (m, P)`` of the rows ``act`` held as equalities (0 on the others).

    Solves ``(G_A G_A^T + reg I) lam_A = c_A + G_A mu`` on the held rows only (free columns ``gf``): they are
    moved to the front, ``k`` wide (the most rows any problem holds), padded with identity rows. Problems that hold
    one or two rows (most) are solved in closed form, the others by LU.
    """
    m, n, p = gf.shape
    count = act.sum(0)
    k = int(count.amax().item()) if p else 0
    if k == 0:
        return torch.zeros_like(cf)
    if k == 1:  # one row at most: lam = (c + g.mu) / |g|^2, the held row picked by a sum over the one-hot act
        ga = (gf * act.unsqueeze(1)).sum(0)  # (n, P)
        rhs = (cf * act).sum(0) + (ga * mu_free).sum(0)
        return act * (rhs / (ga.square().sum(0) + (scalar_like(1.0, count) - count).add_(scalar_like(_REG, count))))
    one, zero = scalar_like(1.0, gf), scalar_like(0.0, gf)
    slot = torch.where(act > zero, act.cumsum(0) - one, k).long()  # (m, P): the held rows' place; k: dropped
    ga = gf.new_zeros(k + 1, n, p).scatter_(0, slot.unsqueeze(1).expand(m, n, p), gf)[:k]  # (k, n, P)
    ca = cf.new_zeros(k + 1, p).scatter_(0, slot, cf)[:k]
    on = torch.where(torch.arange(k, device=gf.device).unsqueeze(1) < count, one, zero)  # (k, P)
    rhs = on * (ca + (ga * mu_free).sum(1))
    gram = (ga.unsqueeze(1) * ga.unsqueeze(0)).sum(2) * on.unsqueeze(1) * on.unsqueeze(0)  # (k, k, P)
    diag = (one - on).add_(scalar_like(_REG, gf))
    # the first two slots by LDL^T (the Gram block is SPD; unlike Cramer's rule this keeps the sum of two
    # near-duplicate rows' multipliers accurate): the solution of every problem holding at most two rows
    a00, a01, a11 = gram[0, 0] + diag[0], gram[0, 1], gram[1, 1] + diag[1]
    ratio = a01 / a00
    lam1 = (rhs[1] - ratio * rhs[0]) / (a11 - ratio * a01)
    held = torch.stack(((rhs[0] - a01 * lam1) / a00, lam1))
    if k > 2:
        held = torch.cat((held, held.new_zeros(k - 2, p)))
        more = (count > scalar_like(2.0, gf)).nonzero().squeeze(1)
        block = gram.index_select(-1, more) + torch.eye(k, dtype=gf.dtype, device=gf.device).unsqueeze(-1) \
            * diag.index_select(-1, more)
        solved = torch.linalg.solve(block.permute(2, 0, 1), rhs.index_select(-1, more).T.unsqueeze(-1))
        held.index_copy_(1, more, solved.squeeze(-1).T)
    return act * (held * on).gather(0, slot.clamp_max(k - 1))


def _project(
    mu: Tensor, g: Tensor, c: Tensor, act: Tensor, fix: Tensor, val: Tensor, lo: Tensor, hi: Tensor, tol: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Projection onto the rows ``act`` held as equalities with the variables ``fix`` held at ``val``.

    Batch-last (see above). Returns ``(x (n, P), multiplier (m, P), nu (n, P), ok (P,))`` (``x`` not clipped to
    the bounds; ``nu`` the held bounds' multipliers, 0 on free variables); ``ok`` where ``x`` meets the hard KKT
    conditions within ``tol``: then it is the hard problem's solution.
    ``act (m, P)`` and ``fix (n, P)`` are 0/1 floats.
    """
    one, tol_t = scalar_like(1.0, mu), scalar_like(tol, mu)
    free = one - fix
    cf = c + _rows_at(g, val * fix)  # the fixed variables' share of each row
    lam = _held_multipliers(g * free, cf, mu * free, act)
    pull = (g * lam.unsqueeze(1)).sum(0)  # G^T lam
    x = free * (mu - pull) + fix * val
    # KKT: x - mu + G^T lam + nu_hi - nu_lo = 0 with nu >= 0 on the bound that is held
    nu = (mu - x - pull) * torch.where(val >= hi, one, scalar_like(-1.0, mu)) * fix
    res = c + _rows_at(g, x)
    scale = c.abs().add_(one) + _rows_at(g.abs(), x.abs())
    neg_tol = scalar_like(-tol, mu)
    ok = (res <= scale * tol_t).all(0) & (lam >= neg_tol).all(0) & (nu >= neg_tol).all(0)
    ok &= ((x >= lo - tol_t) & (x <= hi + tol_t)).all(0)
    return x, lam, nu, ok


def _guess(
    mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float, x_out: Tensor, lam_out: Tensor,
    start: Tensor | None = None,
) -> Tensor:
    """Hard projections on guessed active sets (batch-last); writes the solved columns of ``x_out``, ``lam_out``.

    The first guess holds the rows that ``clip(mu)`` violates and the bounds ``mu`` crosses (or, from a point
    ``start`` inside the bounds, every row it violates and the bounds it touches); each next one adds the rows and
    bounds that the last projection violates and lets go of those whose multiplier came out negative (a primal-dual
    active-set step), for the problems not solved. A guess is kept only where it meets the KKT conditions, so a
    step that cycles costs time, never correctness.
    Returns ``solved (P,)``.
    """
    p = mu.shape[-1]
    solved = torch.zeros(p, dtype=torch.bool, device=mu.device)
    idx = torch.arange(p, device=mu.device)
    if start is None:
        x = torch.minimum(torch.maximum(mu, lo), hi)
        fix = ((mu < lo) | (mu > hi)).to(mu.dtype)
        act = torch.zeros_like(c)
    else:  # from the soft solution's active set (every row it violates, however little) (step 4)
        x = start
        fix = ((x <= lo) | (x >= hi)).to(mu.dtype)
        act = (c + _rows_at(g, x) > 0).to(c.dtype)
    val = x
    m_, g_, c_, lo_, hi_ = mu, g, c, lo, hi
    lam = nu = None  # no multipliers before the first projection: nothing to let go of
    one, zero, neg_tol = scalar_like(1.0, mu), scalar_like(0.0, mu), scalar_like(-tol, mu)
    thr = c.abs().add_(one).mul_(scalar_like(tol, mu))  # a row counts as violated above this
    for _ in range(_GUESSES):
        r = c_ + _rows_at(g_, x)
        # act and fix are 0/1 floats: torch.where sets and clears them without a bool -> float cast
        if lam is None:
            act = torch.where(r > thr, one, act)
            out = ((x < lo_) | (x > hi_)) & (fix == zero)
        else:  # held rows and bounds whose multiplier came out negative are let go; violated ones are added
            act = torch.where(r > thr, one, torch.where(lam >= neg_tol, act, zero))
            out = ((x < lo_) | (x > hi_)) & ((fix == zero) | (nu < neg_tol))
            fix = torch.where(nu >= neg_tol, fix, zero)
        val = torch.where(out, torch.minimum(torch.maximum(x, lo_), hi_), val)
        fix = torch.where(out, one, fix)
        x, lam, nu, ok = _project(m_, g_, c_, act, fix, val, lo_, hi_, tol)
        # index_select with one nonzero per round: boolean masks would each run their own
        good = ok.nonzero().squeeze(1)
        done = idx.index_select(0, good)
        x_out.index_copy_(1, done, torch.minimum(torch.maximum(x.index_select(1, good), _cols(lo_, good)),
                                                 _cols(hi_, good)))
        lam_out.index_copy_(1, done, lam.index_select(1, good))
        solved.index_fill_(0, done, True)
        keep = (~ok).nonzero().squeeze(1)
        if keep.numel() == 0:
            break
        idx, x, act, fix, val, lam, nu, thr = (t.index_select(-1, keep) for t in (idx, x, act, fix, val, lam, nu, thr))
        m_, g_, c_, lo_, hi_ = m_.index_select(1, keep), g_.index_select(2, keep), c_.index_select(1, keep), \
            _cols(lo_, keep), _cols(hi_, keep)
    return solved


def _dual_active_set(
    mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float, iters: int
) -> tuple[Tensor, Tensor, Tensor]:
    """The hard problem by the dual active-set method of Goldfarb and Idnani (1983), batch-last.

    The last resort for the few problems whose guesses and polish failed: slow (one projection per change of the
    active set) but finite. From the unconstrained minimum ``x = mu``, the most violated row or bound is
    enforced step by step along the path on which the solution and its multipliers move linearly; where a held
    row's or bound's multiplier would turn negative first, that one is let go and the step goes on. Multipliers
    stay >= 0 all along, so the point where nothing is violated is ``a*``. Returns ``(x, multiplier, ok)`` with
    ``ok`` where it ended within ``iters`` steps and passes the KKT check.
    """
    n, p = mu.shape
    m = c.shape[0]
    x, lam, nu = mu.clone(), torch.zeros_like(c), torch.zeros_like(mu)
    act, fix, val = torch.zeros_like(c), torch.zeros_like(mu), torch.zeros_like(mu)
    part_r, part_b, part_v = torch.zeros_like(c), torch.zeros_like(mu), torch.zeros_like(mu)  # being enforced
    done = torch.zeros(p, dtype=torch.bool, device=mu.device)
    rows = torch.arange(m, device=mu.device).unsqueeze(1)
    cols = torch.arange(n, device=mu.device).unsqueeze(1)
    for _ in range(iters):
        busy = (part_r.amax(0) > 0) | (part_b.amax(0) > 0)
        over_r, at_r = torch.where(act > 0, -1.0, (c + _rows_at(g, x)) / (1.0 + c.abs())).max(0)
        up, down = torch.where(fix > 0, -1.0, x - hi), torch.where(fix > 0, -1.0, lo - x)
        over_b, at_b = torch.maximum(up, down).max(0)
        pick = ~busy & ~done & (torch.maximum(over_r, over_b) > tol)
        done |= ~busy & ~pick
        if bool(done.all()):
            break
        by_row = pick & (over_r >= over_b)
        by_bound = pick & ~by_row
        part_r = torch.where((rows == at_r) & by_row, 1.0, part_r)
        hold = (cols == at_b) & by_bound
        part_b = torch.where(hold, 1.0, part_b)
        part_v = torch.where(hold, torch.where(up.gather(0, at_b.unsqueeze(0)) > 0, hi, lo).expand(n, p), part_v)
        act_t, fix_t = torch.maximum(act, part_r), torch.maximum(fix, part_b)
        val_t = torch.where(part_b > 0, part_v, val)
        x_t, lam_t, nu_t, _ = _project(mu, g, c, act_t, fix_t, val_t, lo, hi, tol)
        # the first held multiplier to reach 0 along lam + t (lam_t - lam), t in [0, 1]
        inf = scalar_like(float("inf"), lam)
        t_r = torch.where((act > 0) & (lam_t < 0), lam / (lam - lam_t).clamp_min(1e-300), inf)
        t_b = torch.where((fix > 0) & (nu_t < 0), nu / (nu - nu_t).clamp_min(1e-300), inf)
        block_r, j_r = t_r.min(0)
        block_b, j_b = t_b.min(0)
        t = torch.minimum(torch.minimum(block_r, block_b), torch.ones_like(block_r)).clamp_min(0.0)
        t = torch.where(done, 0.0, t)
        x, lam, nu = x + t * (x_t - x), lam + t * (lam_t - lam), nu + t * (nu_t - nu)
        full = (t >= 1.0) & ~done
        drop_r = ~full & ~done & (block_r <= block_b)
        drop_b = ~full & ~done & ~drop_r
        act = torch.where(full, act_t, torch.where((rows == j_r) & drop_r, 0.0, act))
        fix = torch.where(full, fix_t, torch.where((cols == j_b) & drop_b, 0.0, fix))
        val = torch.where(full, val_t, val)
        lam, nu = lam * torch.maximum(act, part_r), nu * torch.maximum(fix, part_b)
        part_r, part_b = torch.where(full, 0.0, part_r), torch.where(full, 0.0, part_b)
    x_f, lam_f, _, ok = _project(mu, g, c, act, fix, val, lo, hi, tol)
    return torch.minimum(torch.maximum(x_f, lo), hi), lam_f, ok & done


def _bounds(value: float | Tensor, n: int, p: int, device: torch.device, name: str) -> Tensor:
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
    by :func:`_bounds`)."""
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
    (m, n), p = g.shape[:2], mu.shape[1]
    lo, hi = _bounds(low, n, p, mu.device, "low"), _bounds(high, n, p, mu.device, "high")
    if (low > high) if isinstance(low, (int, float)) and isinstance(high, (int, float)) else (lo > hi).any():
        raise ValueError("low must not exceed high")
    # Screen in the input precision: clip(mu) solves every problem it satisfies; float64 only for the rest.
    dtype = mu.dtype if mu.dtype in (torch.float32, torch.float64) else torch.float32
    mu, g, c = mu.to(dtype), g.to(dtype), c.to(dtype)
    action = torch.minimum(torch.maximum(mu, lo.to(dtype)), hi.to(dtype))
    multiplier = torch.zeros_like(c)
    feasible = torch.ones(p, dtype=torch.bool, device=mu.device)
    r, norm = c, None
    for j in range(n):  # each a contiguous (m, P) multiply-add
        r = torch.addcmul(r, g[:, j], action[j])
        norm = g[:, j].square() if norm is None else torch.addcmul(norm, g[:, j], g[:, j])
    # met within tol in action distance: r_k / |G_k| <= tol (1 + |c_k| / |G_k|), the same for a row at any scale
    # (a norm that underflows only makes the test stricter)
    rows = (r > (c.abs() + norm.sqrt_()).mul_(scalar_like(tol, c))).any(0).nonzero().squeeze(-1)
    if rows.numel():
        last = lambda t: t.index_select(-1, rows).to(torch.float64)  # noqa: E731
        mu_t, c_t, g_t = last(mu), last(c), last(g)  # (n, P'), (m, P'), (m, n, P')
        norm = g_t.square().sum(1).sqrt_()  # (m, P')
        lo_t, hi_t = _cols(lo, rows), _cols(hi, rows)  # (n, 1) or (n, P')
        # a row can be acted on unless its value changes over the box by at most _NULL |c_k|; each row is judged
        # on its own (not against the other rows), so scaling one row changes nothing
        reach = torch.maximum(lo_t.abs(), hi_t.abs()).square().sum(0).sqrt_()  # (1,) or (P'): max |a| in the box
        live = norm * reach > c_t.abs().mul_(scalar_like(_NULL, norm))
        inv = torch.where(live, norm.reciprocal(), scalar_like(0.0, norm))
        gn, cn = g_t * inv.unsqueeze(1), torch.where(live, c_t * inv, scalar_like(-1.0, norm))
        w = torch.full((m,), float(soft_weight), dtype=torch.float64, device=mu.device)
        if priority is not None:
            if priority.shape != (m,):
                raise ValueError(f"priority must have shape ({m},), got {tuple(priority.shape)}")
            w = torch.where(priority.to(mu.device), float(hard_weight), w)
        # Guessed active sets first (step 2); most problems settle in one or two cheap projections.
        hard, lam = torch.empty_like(mu_t), torch.empty_like(c_t)
        solved = _guess(mu_t, gn, cn, lo_t, hi_t, tol, hard, lam)
        rest = (~solved).nonzero().squeeze(-1)
        if rest.numel():
            mu_r, g_r, c_r, lo_r, hi_r = (_cols(t, rest) for t in (mu_t, gn, cn, lo_t, hi_t))
            first = lambda t: t.movedim(-1, 0).contiguous()  # noqa: E731  (Newton runs batch-first)
            soft = _soft_newton(first(mu_r), first(g_r), first(c_r), w.expand(rest.numel(), m), first(lo_r),
                                first(hi_r)).T.contiguous()
            # polish (step 4): guesses from the soft solution's active set, the first of them its projection
            h_, l_ = torch.empty_like(soft), torch.empty_like(c_r)
            ok_ = _guess(mu_r, g_r, c_r, lo_r, hi_r, tol, h_, l_, start=soft)
            left = (~ok_).nonzero().squeeze(-1)
            if left.numel():
                x3, l3, ok3 = _dual_active_set(*(_cols(t, left) for t in (mu_r, g_r, c_r, lo_r, hi_r)), tol,
                                               4 * (m + n))
                h_[:, left[ok3]], l_[:, left[ok3]], ok_[left[ok3]] = x3[:, ok3], l3[:, ok3], True
            soft_lam = w.unsqueeze(1) * (c_r + _rows_at(g_r, soft)).clamp_min(0.0)
            hard[:, rest] = torch.where(ok_, h_, soft)
            lam[:, rest] = torch.where(ok_, l_, soft_lam)
            solved[rest] = ok_
        solved &= ~((~live) & (c_t > 0)).any(0)  # a row that cannot be acted on is violated at every a
        action.index_copy_(1, rows, hard.to(dtype))
        multiplier.index_copy_(1, rows, (lam * inv).to(dtype))  # back to the rows' own scale
        feasible.index_copy_(0, rows, solved)
    return JointProjection(action, multiplier, feasible)

"""Hard projections onto active sets of the joint QP, batch-last (steps 2 and 4 of :mod:`safe_marl.safety.joint`).

An active set holds some rows as equalities and some variables at a bound; :func:`_project` solves the projection
onto it and checks the hard KKT conditions, :func:`_guess` tries a few guessed active sets per problem. Rows
are normalised to ``|G_k| = 1`` and float64.
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.safety.tensors import scalar_like

_GUESSES = 3  # guessed active sets tried per problem, each from the last projection
_REG = 1e-11  # ridge on the polish Gram matrix: dependent active rows (three agents in a row) stay solvable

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

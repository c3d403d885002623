"""One projection of all agents' actions at once: a batched QP over the joint action, with a soft fallback.

With the joint action ``a`` ``(*batch, n)`` (``n = 2N``), rows ``r_k(a) = c_k + G_k a`` ``(*batch, m)`` and bounds
``low <= a <= high``, the **hard problem** is

    ``a* = argmin_a ||a - mu||^2 / 2   s.t.   r_k(a) <= 0 (k = 1..m),   low <= a <= high``.

When it is infeasible, the **soft problem** (always feasible, strictly convex, a unique solution) is solved instead:

    ``a_soft = argmin_{low <= a <= high} ||a - mu||^2 / 2 + sum_k (w_k / 2) (max(0, r_k(a)) / |G_k|)^2``

with ``w_k = hard_weight`` for the priority rows (the box signals, whose violation is a hard failure) and
``soft_weight`` for the others (``hard_weight / soft_weight = 1e4``: the box rows win any conflict). Dividing by
``|G_k|`` measures a violation as the action distance to the row's plane, so weights mean the same for every row.
Rows with ``|G_k| ~ 0`` cannot be acted on and are left out of the soft problem (they still count for
feasibility). The bounds stay hard in both problems, so the result is always executable as it is.

Method, batched over ``*batch`` with no loop over it:

1. ``clip(mu)`` settles every problem it satisfies (it is then the projection).
2. Guessed active sets: the rows ``clip(mu)`` violates and the bounds ``mu`` crosses are held as equalities and
   the projection onto them solved; rows and bounds it still violates are added, up to three rounds. A guess is
   kept only if it meets the hard KKT conditions (primal feasible, multipliers >= 0) within ``tol``, so it is
   then ``a*`` exactly. Most problems end here.
3. The rest: the soft problem is minimised by projected Newton (Bertsekas 1982) with a batched Armijo search
   along the projection arc, with the weights raised in stages (continuation), at most 40 iterations a stage;
   the objective is piecewise quadratic, so Newton normally ends on its exact minimiser ``a_soft``. Known
   limitation: on rare ill-conditioned learned-like rows it stalls short of it (1 case in the first ~6,900 of
   the slow reference test); a feasible problem is then reported infeasible, its action ~4e-3 from ``a*``.
4. Polish: the rows violated at ``a_soft`` and the bounds it touches are the active set of the hard problem; its
   projection is kept if it meets the hard KKT conditions. Otherwise the problem is reported infeasible and
   ``a_soft`` is returned. A feasible problem fails to polish only when it is degenerate at the tolerance; then
   ``a_soft`` is within ``|lambda| / soft_weight`` of ``a*`` and the case is counted as infeasible.

With the analytic signal model (:mod:`safe_marl.safety.analytic`) the rows are exact only for actions inside the
bounds (the env clips), which is why the bounds are hard constraints here and every returned action lies inside
them. Tested against OSQP on the same problems (``tests/test_joint.py``).

All maths runs in float64 (the weights make the Newton systems ill-conditioned in float32).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.validation import all_finite

HARD_WEIGHT = 1e8
SOFT_WEIGHT = 1e4
_STEPS = torch.tensor([2.0**-i for i in range(30)], dtype=torch.float64)  # Armijo step sizes, tried at once
_SIGMA = 1e-4  # Armijo's sufficient-decrease fraction
_NEWTON_ITERS = 40
_CONTINUATION = (1e-6, 1e-4, 1e-2, 1.0)
_GUESSES = 3
_REG = 1e-11  # ridge on the polish Gram matrix: dependent active rows (three agents in a row) stay solvable
_NULL = 1e-9  # relative row norm under which a row cannot be acted on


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


def _project(
    mu: Tensor, g: Tensor, c: Tensor, act: Tensor, fix: Tensor, val: Tensor, lo: Tensor, hi: Tensor, tol: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Projection onto the rows ``act`` held as equalities with the variables ``fix`` held at ``val``.

    Returns ``(x, multiplier, ok)`` (``x`` not clipped to the bounds); ``ok`` where ``x`` meets the hard KKT
    conditions within ``tol``: then it is the hard problem's solution. ``act (P, m)`` and ``fix (P, n)`` are 0/1 floats.
    """
    free = 1.0 - fix
    gf = g * free.unsqueeze(-2)
    cf = c + (g @ (val * fix).unsqueeze(-1)).squeeze(-1)  # the fixed variables' share of each row
    gram = (gf @ gf.transpose(1, 2)) * act.unsqueeze(-1) * act.unsqueeze(-2)
    gram = gram + torch.diag_embed(1.0 - act + _REG)
    rhs = act * (cf + (gf @ (mu * free).unsqueeze(-1)).squeeze(-1))
    lam = torch.linalg.solve(gram, rhs.unsqueeze(-1)).squeeze(-1) * act
    pull = (g.transpose(1, 2) @ lam.unsqueeze(-1)).squeeze(-1)
    x = free * (mu - pull) + fix * val
    # KKT: x - mu + G^T lam + nu_hi - nu_lo = 0 with nu >= 0 on the bound that is held
    nu = (mu - x - pull) * torch.where(val >= hi, 1.0, -1.0)
    res = c + (g @ x.unsqueeze(-1)).squeeze(-1)
    scale = 1.0 + c.abs() + (g.abs() @ x.abs().unsqueeze(-1)).squeeze(-1)
    ok = (res <= tol * scale).all(-1) & (lam >= -tol).all(-1)
    ok &= ((nu >= -tol) | (fix == 0)).all(-1) & ((x >= lo - tol) & (x <= hi + tol)).all(-1)
    return x, lam, ok


def _polish(
    a: Tensor, mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Hard projection on the active set read off the soft solution ``a``."""
    act = (c + (g @ a.unsqueeze(-1)).squeeze(-1) > 0).to(a.dtype)
    fix = ((a <= lo) | (a >= hi)).to(a.dtype)
    x, lam, ok = _project(mu, g, c, act, fix, a, lo, hi, tol)
    return torch.minimum(torch.maximum(x, lo), hi), lam, ok


def _guess(
    mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float, x_out: Tensor, lam_out: Tensor,
    start: Tensor | None = None,
) -> Tensor:
    """Hard projections on guessed active sets; writes the solved rows of ``x_out``, ``lam_out``, returns them.

    The first guess holds the rows that ``clip(mu)`` violates and the bounds ``mu`` crosses (or, from a point
    ``start`` inside the bounds, the rows it violates and the bounds it touches); each next one adds the rows and
    bounds that the last projection still violates (nothing is dropped), for the rows not solved.
    """
    solved = torch.zeros(mu.shape[0], dtype=torch.bool, device=mu.device)
    idx = torch.arange(mu.shape[0], device=mu.device)
    if start is None:
        x = torch.minimum(torch.maximum(mu, lo), hi)
        act, fix, val = torch.zeros_like(c), ((mu < lo) | (mu > hi)).to(mu.dtype), x
    else:
        x = start
        act, fix, val = torch.zeros_like(c), ((x <= lo) | (x >= hi)).to(mu.dtype), x
    m_, g_, c_, lo_, hi_ = mu, g, c, lo, hi
    for _ in range(_GUESSES):
        r = c_ + (g_ @ x.unsqueeze(-1)).squeeze(-1)
        act = torch.maximum(act, (r > tol * (1.0 + c_.abs())).to(act.dtype))
        out = ((x < lo_) | (x > hi_)) & (fix == 0)
        val = torch.where(out, torch.minimum(torch.maximum(x, lo_), hi_), val)
        fix = torch.maximum(fix, out.to(fix.dtype))
        x, lam, ok = _project(m_, g_, c_, act, fix, val, lo_, hi_, tol)
        done = idx[ok]
        x_out[done] = torch.minimum(torch.maximum(x[ok], lo_ if lo_.shape[0] == 1 else lo_[ok]),
                                    hi_ if hi_.shape[0] == 1 else hi_[ok])
        lam_out[done] = lam[ok]
        solved[done] = True
        keep = ~ok
        if not keep.any():
            break
        idx, x, act, fix, val = idx[keep], x[keep], act[keep], fix[keep], val[keep]
        m_, g_, c_ = m_[keep], g_[keep], c_[keep]
        lo_, hi_ = (lo_ if lo_.shape[0] == 1 else lo_[keep]), (hi_ if hi_.shape[0] == 1 else hi_[keep])
    return solved


def _bounds(value: float | Tensor, n: int, ref: Tensor, name: str) -> Tensor:
    b = torch.as_tensor(value, dtype=torch.float64, device=ref.device)
    if not torch.isfinite(b).all():
        raise ValueError(f"non-finite values in {name}")
    try:
        return torch.broadcast_to(b, (*ref.shape[:-1], n)).reshape(-1, n) if b.dim() > 1 else b.expand(1, n)
    except RuntimeError as err:
        raise ValueError(f"{name} of shape {tuple(b.shape)} does not broadcast to {(*ref.shape[:-1], n)}") from err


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

    Returns:
        :class:`JointProjection`: ``action (*batch, n)``, ``multiplier (*batch, m)``, ``feasible (*batch,)``.
    """
    if g.dim() < 2 or mu.shape != g.shape[:-2] + g.shape[-1:] or c.shape != g.shape[:-1]:
        raise ValueError(
            f"shape mismatch: mu {tuple(mu.shape)}, g {tuple(g.shape)}, c {tuple(c.shape)}; "
            "expected (*batch, n), (*batch, m, n), (*batch, m)"
        )
    for name, x in (("mu", mu), ("g", g), ("c", c)):
        if not all_finite(x):
            raise ValueError(f"non-finite values in {name}")
    if not 0 < soft_weight <= hard_weight:
        raise ValueError(f"need 0 < soft_weight <= hard_weight, got {soft_weight} and {hard_weight}")
    batch, (m, n) = mu.shape[:-1], g.shape[-2:]
    lo, hi = _bounds(low, n, mu, "low"), _bounds(high, n, mu, "high")
    if (lo > hi).any():
        raise ValueError("low must not exceed high")
    # Screen in the input precision: clip(mu) solves every problem it satisfies; float64 only for the rest.
    dtype = mu.dtype if mu.dtype in (torch.float32, torch.float64) else torch.float32
    mu2, g2, c2 = mu.reshape(-1, n).to(dtype), g.reshape(-1, m, n).to(dtype), c.reshape(-1, m).to(dtype)
    action = torch.minimum(torch.maximum(mu2, lo.to(dtype)), hi.to(dtype))
    multiplier = torch.zeros_like(c2)
    feasible = torch.ones(mu2.shape[0], dtype=torch.bool, device=mu.device)
    r = c2
    for j in range(n):  # n small addcmuls beat one batched matmul of tiny matrices on the CPU
        r = torch.addcmul(r, g2[..., j], action[:, j : j + 1])
    rows = (r > tol * (1.0 + c2.abs())).any(-1).nonzero().squeeze(-1)
    if rows.numel():
        take = lambda t: t if t.shape[0] == 1 else t[rows]  # noqa: E731
        f64 = lambda t: t[rows].to(torch.float64)  # noqa: E731
        mu_p, g_p, c_p, lo_p, hi_p = f64(mu2), f64(g2), f64(c2), take(lo), take(hi)
        norm = g_p.norm(dim=-1)
        live = norm > _NULL * norm.amax(-1, keepdim=True).clamp_min(1e-300)
        inv = torch.where(live, 1.0 / norm.clamp_min(1e-300), 0.0)
        gn, cn = g_p * inv.unsqueeze(-1), torch.where(live, c_p * inv, -1.0)
        w = torch.full((m,), float(soft_weight), dtype=torch.float64, device=mu.device)
        if priority is not None:
            if priority.shape != (m,):
                raise ValueError(f"priority must have shape ({m},), got {tuple(priority.shape)}")
            w = torch.where(priority.to(mu.device), float(hard_weight), w)
        # Guessed active sets first: the rows clip(mu) violates, then those each projection still violates
        # (rows are only added); most problems settle in one or two cheap projections.
        hard, lam = torch.empty_like(mu_p), torch.empty_like(c_p)
        solved = _guess(mu_p, gn, cn, lo_p, hi_p, tol, hard, lam)
        w = w.expand(rows.numel(), m)
        rest = (~solved).nonzero().squeeze(-1)
        if rest.numel():
            take_r = lambda t: t if t.shape[0] == 1 else t[rest]  # noqa: E731
            soft = _soft_newton(mu_p[rest], gn[rest], cn[rest], w[rest], take_r(lo_p), take_r(hi_p))
            h_, l_, ok_ = _polish(soft, mu_p[rest], gn[rest], cn[rest], take_r(lo_p), take_r(hi_p), tol)
            # a feasible problem whose soft solution missed some of the hard active set: grow that set from it
            again = (~ok_).nonzero().squeeze(-1)
            if again.numel():
                take_a = lambda t: t if t.shape[0] == 1 else t[again]  # noqa: E731
                r_ = rest[again]
                x2, l2 = torch.empty_like(soft[again]), torch.empty_like(l_[again])
                ok2 = _guess(mu_p[r_], gn[r_], cn[r_], take_a(take_r(lo_p)), take_a(take_r(hi_p)), tol, x2, l2,
                             start=soft[again])
                h_[again[ok2]], l_[again[ok2]], ok_[again[ok2]] = x2[ok2], l2[ok2], True
            soft_lam = w[rest] * (cn[rest] + (gn[rest] @ soft.unsqueeze(-1)).squeeze(-1)).clamp_min(0.0)
            hard[rest] = torch.where(ok_.unsqueeze(-1), h_, soft)
            lam[rest] = torch.where(ok_.unsqueeze(-1), l_, soft_lam)
            solved[rest] = ok_
        solved &= ~((~live) & (c_p > 0)).any(-1)  # a row that cannot be acted on is violated at every a
        action[rows] = hard.to(dtype)
        multiplier[rows] = (lam * inv).to(dtype)  # back to the rows' own scale
        feasible[rows] = solved
    return JointProjection(
        action.reshape(mu.shape).to(mu.dtype), multiplier.reshape(c.shape).to(mu.dtype), feasible.reshape(batch)
    )

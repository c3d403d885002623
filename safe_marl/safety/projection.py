"""Safety-layer action corrections of Dalal et al. (2018) as batched torch maths.

Every agent's linearised constraints are ``c_k + g_k^T a <= 0`` (k = 1..K) with
``mu (*batch, d)``, ``g (*batch, K, d)`` and ``c (*batch, K)``.

:func:`closed_form_correction` acts on the most violated row alone; :func:`exact_correction` solves the QP with the
box exactly for ``d = 2``: this module checks the inputs, screens in the input precision and stages the solver
(:func:`_solve`); the candidate active sets are in :mod:`safe_marl.safety._exact_families`, the least-violation
LP of infeasible problems in :mod:`safe_marl.safety._least_violation`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.safety._exact_families import _enumerate, _settle, _take
from safe_marl.safety._least_violation import _lp_dual
from safe_marl.safety.tensors import NULL_ROW, scalar_like  # scalar_like: also importable from here, where it used to live
from safe_marl.validation import all_finite



class ExactProjection(NamedTuple):
    """Result of :func:`exact_correction`."""

    action: Tensor  # (*batch, d)
    multiplier: Tensor  # (*batch, K)
    feasible: Tensor  # (*batch,) bool


def _validate(mu: Tensor, g: Tensor, c: Tensor) -> None:
    """Raise ValueError on mismatched shapes or non-finite entries."""
    if g.dim() < 2 or mu.shape != g.shape[:-2] + g.shape[-1:] or c.shape != g.shape[:-1]:
        raise ValueError(
            f"shape mismatch: mu {tuple(mu.shape)}, g {tuple(g.shape)}, c {tuple(c.shape)}; "
            "expected (*batch, d), (*batch, K, d), (*batch, K)"
        )
    for name, x in (("mu", mu), ("g", g), ("c", c)):
        if not all_finite(x):
            raise ValueError(f"non-finite values in {name}")


def closed_form_correction(mu: Tensor, g: Tensor, c: Tensor, eps: float = 1e-8) -> tuple[Tensor, Tensor]:
    """Correct ``mu`` along the single most violated constraint (thesis eq. 2.8-2.9).

    ``lambda_k = [(g_k^T mu + c_k) / (g_k^T g_k)]^+`` (0 where ``g_k^T g_k <= eps``),
    ``k* = argmax_k lambda_k``, ``a* = mu - lambda_{k*} g_{k*}``.

    Args:
        mu: proposed actions, ``(*batch, d)``.
        g: constraint gradients, ``(*batch, K, d)``.
        c: constraint values at ``a = 0``, ``(*batch, K)``.
        eps: squared-norm threshold under which a constraint cannot be acted on.

    Returns:
        ``(action (*batch, d), multiplier (*batch, K))``; the multiplier holds
            ``lambda_{k*}`` at ``k*`` and zeros elsewhere.
    """
    _validate(mu, g, c)
    return _closed_form(mu, g, c, eps)


def _closed_form(mu: Tensor, g: Tensor, c: Tensor, eps: float = 1e-8, multipliers: bool = True
                 ) -> tuple[Tensor, Tensor | None]:
    """:func:`closed_form_correction` without the input checks (for callers that made them, e.g. the layer).

    ``multipliers=False`` returns ``None`` for them (two ops fewer, for callers that drop them).
    """
    if c.shape[-1] == 0:
        return mu.clone(), c.clone() if multipliers else None
    # Summing over d by explicit addcmul beats (g * mu).sum(-1) ~3x: tiny last-dim
    # reductions are slow. unbind gives the views g[..., j] in one call, and the temporaries are updated in
    # place: at small batches each op's Python overhead is most of its cost.
    v, gg = c, None
    for j, gj in enumerate(g.unbind(-1)):
        v = torch.addcmul(v, gj, mu[..., j : j + 1])
        gg = gj * gj if gg is None else torch.addcmul(gg, gj, gj)
    # 0 where g_k^T g_k <= eps: as multiplying by sign((gg - eps)^+), since v^+ / gg^+ is never -0 (v is a sum
    # that starts from the signals' matmul, which yields +0 for zero)
    lam = v.clamp_min(0.0).div_(gg.clamp_min(eps)).masked_fill_(gg <= scalar_like(eps, gg), 0.0)
    lam_max, k = lam.max(-1, keepdim=True)
    g_k = g.gather(-2, k.unsqueeze(-1).expand(*k.shape, g.shape[-1])).squeeze(-2)
    action = torch.addcmul(mu, lam_max, g_k, value=-1.0)
    return action, torch.zeros_like(lam).scatter_(-1, k, lam_max) if multipliers else None


def _bound_rows(low: float | Tensor, high: float | Tensor, batch: torch.Size, ref: Tensor
                ) -> tuple[Tensor, Tensor]:
    """Validated ``(lo, hi)``, one row per problem of the flattened ``batch``: ``(1, 2)`` each when shared by all
    problems, else ``(P, 2)`` (``P = prod(batch)``), in ``ref``'s dtype and device."""
    out = []
    for name, value in (("low", low), ("high", high)):
        b = torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
        if not torch.isfinite(b).all():  # checked before broadcasting, so it stays cheap
            raise ValueError(f"non-finite values in {name}")
        try:
            full = torch.broadcast_to(b, (*batch, 2))
        except RuntimeError as err:
            raise ValueError(f"{name} of shape {tuple(b.shape)} does not broadcast to {(*batch, 2)}") from err
        shared = all(size == 1 for size in b.shape[:-1])  # the same bounds for every row stay (1, 2):
        out.append(b.reshape(-1).expand(2).reshape(1, 2) if shared else full.reshape(-1, 2).contiguous())
    if (torch.as_tensor(low) > torch.as_tensor(high)).any():
        raise ValueError("low must not exceed high")
    return out[0], out[1]


def _solve(
    mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float, fallback: Tensor | None = None,
    screened: bool = False, lp_dtype: torch.dtype = torch.float64,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact QP on flat unit rows (:func:`_unit_rows`) ``mu (n, 2)``, ``g (n, K, 2)``, ``c (n, K)``, ``lo/hi (n or
    1, 2)``.

    Families of active sets run cheapest first; a row settles in the first family whose
    farthest dual-feasible candidate is primal feasible (it is then the KKT point) and
    later stages overwrite the rows still pending. ``fallback (n, 2)`` marks the inner
    solve of the least-violation set: its unsolved rows take these points. ``screened``:
    family 0 has already failed on every row (the caller ran it), so it is skipped. ``lp_dtype``:
    the precision of the least-violation LP (its point is verified, and a degenerate one is solved again).
    """
    n, k = c.shape
    take = _take

    def rows_last(rows: Tensor | None) -> tuple[Tensor, ...]:
        gt = take(g, rows).permute(2, 1, 0).contiguous()
        return take(mu, rows).t(), gt, take(c, rows).t().contiguous(), take(lo, rows).t(), take(hi, rows).t()

    def settle(kind: int, rows: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        return _settle(kind, mu, g, c, lo, hi, tol, rows)

    if screened and k > 1:  # the pair family on every row: no copy of the pending ones
        action, multiplier, done = settle(1, None)
        feasible, pending = done.clone(), (~done).nonzero().squeeze(1)
    elif screened:
        action, multiplier = torch.maximum(torch.minimum(mu, hi), lo), torch.zeros_like(c)
        feasible = torch.zeros(n, dtype=torch.bool, device=mu.device)
        pending = torch.arange(n, device=mu.device)
    else:
        action, multiplier, done = settle(0, None)  # safe proposals settle here with x = mu exactly
        feasible, pending = done.clone(), (~done).nonzero().squeeze(1)
    if pending.numel() and k > 1 and not screened:
        x, lam, done = settle(1, pending)
        action.index_copy_(0, pending, x)
        multiplier.index_copy_(0, pending, lam)
        feasible[pending[done]] = True
        pending = pending[~done]
    retry = pending
    if pending.numel() and fallback is None:
        # Mostly infeasible rows. If the least violation t* is positive, the answer is the
        # least-violating action nearest to mu: the projection onto {c - t* + g^T a <= 0}.
        _, gt, ct, lt, ht = rows_last(pending)
        x, best, unique = _lp_dual(*(t.to(lp_dtype) for t in (gt, ct, lt, ht)))
        x, best = x.to(gt.dtype), best.to(gt.dtype)
        bound = torch.maximum(lt.abs(), ht.abs()).unsqueeze(1)
        slack = tol * (1.0 + (ct.abs() + (gt.abs() * bound).sum(0)).amax(0))
        empty = best > slack
        t = gt * x.unsqueeze(1)
        unique &= (ct + t[0] + t[1]).amax(0) <= best + slack  # the vertex really attains t*
        rows, retry = pending[empty & ~unique], pending[~empty]
        action.index_copy_(0, pending, x.t())
        multiplier.index_fill_(0, pending, 0.0)
        if rows.numel():
            shifted = c[rows] - best[empty & ~unique].unsqueeze(1)
            action[rows] = _solve(mu[rows], g[rows], shifted, take(lo, rows), take(hi, rows), tol, action[rows])[0]
    if retry.numel():  # feasible rows left: the edge family, then the direct primal enumeration
        x, lam, done = settle(2, retry)
        rows = retry[done]
        action.index_copy_(0, rows, x[done])
        multiplier.index_copy_(0, rows, lam[done])
        feasible[rows] = True
        retry = retry[~done]
    if retry.numel():
        x, lam, found = _enumerate(mu[retry], g[retry], c[retry], take(lo, retry), take(hi, retry), tol)
        rows = retry[found]
        action[rows], multiplier[rows], feasible[rows] = x[found], lam[found], True
        if fallback is not None:
            rows = retry[~found]
            action[rows] = fallback[rows]
    return torch.maximum(torch.minimum(action, hi), lo), multiplier.clamp_min(0.0), feasible


@torch.no_grad()
def exact_correction(
    mu: Tensor, g: Tensor, c: Tensor, low: float | Tensor = -1.0, high: float | Tensor = 1.0, tol: float = 1e-6
) -> ExactProjection:
    """Exact Euclidean projection of ``mu`` onto the linearised safe set within the box (d = 2).

    ``a* = argmin_a |a - mu|^2 / 2  s.t.  c_k + g_k^T a <= 0 (k = 1..K),  low <= a <= high``;
    ``a* = mu - sum_k lambda_k g_k - nu`` with KKT multipliers ``lambda, nu >= 0``. If the
    set is empty, ``a*`` is the point nearest to ``mu`` among the least-violating actions
    ``argmin_{low <= a <= high} max_k (c_k + g_k^T a) / |g_k|`` (violations in action distance),
    with ``lambda = 0``. A row is met within ``tol`` in action distance, ``(c_k + g_k^T a) / |g_k|
    <= tol (1 + |terms| / |g_k|)``, so scaling a row changes nothing (the float32 screen uses
    ``max(tol, 32 eps)``). A row whose value changes over the box by at most ``1e-9 |c_k|`` (e.g.
    ``g_k = 0``) cannot be acted on: it is left out, and if violated the problem is infeasible,
    with ``a*`` what the other rows give. float32 inputs are screened in float32 (the clip or one
    row's projection) and the rest is solved in float64, the least-violation LP aside. No autograd.

    Args:
        mu: proposed actions, ``(*batch, 2)``.
        g: constraint gradients, ``(*batch, K, 2)``.
        c: constraint values at ``a = 0``, ``(*batch, K)``.
        low: lower action bounds, a float or broadcastable to ``(*batch, 2)``.
        high: upper action bounds, a float or broadcastable to ``(*batch, 2)``.
        tol: feasibility tolerance.

    Returns:
        :class:`ExactProjection` with ``action (*batch, 2)``, ``multiplier (*batch, K)``
            (signal-constraint multipliers) and ``feasible (*batch,)``.
    """
    _validate(mu, g, c)
    return _exact(mu, g, c, low, high, tol)


def _unit_rows(g: Tensor, c: Tensor, reach: float | Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Rows ``g (n, K, 2)``, ``c (n, K)`` divided by ``|g_k|``: row values become signed action distances.

    A row whose value changes over the box by at most ``NULL_ROW |c_k|`` (``|g_k| max|a| <= NULL_ROW |c_k|``, e.g.
    ``g_k = 0``) cannot be acted on: it becomes ``0^T a - 1 <= 0`` (never active), and if it is violated
    (``c_k > 0``) its problem is infeasible whatever the action.

    Args: ``reach`` the largest ``|a|`` in the box, a float or ``(n or 1, 1)``.
    Returns ``(g_unit (n, K, 2), c_unit (n, K), 1 / |g_k|`` (0 where left out) ``(n, K), violated (n,))``.
    """
    norm = torch.addcmul(g[..., 0] * g[..., 0], g[..., 1], g[..., 1]).sqrt_()  # float64: 0 only below ~1e-154
    live = norm * reach > NULL_ROW * c.abs()
    inv = torch.where(live, norm.reciprocal(), 0.0)
    return g * inv.unsqueeze(-1), torch.where(live, c * inv, -1.0), inv, ((c > 0) & ~live).any(-1)


def _exact(mu: Tensor, g: Tensor, c: Tensor, low: float | Tensor = -1.0, high: float | Tensor = 1.0,
           tol: float = 1e-6) -> ExactProjection:
    """:func:`exact_correction` without the finiteness checks (for callers that made them, e.g. the layer)."""
    if mu.shape[-1] != 2:
        raise ValueError(f"exact_correction is exact only for 2-D actions, got d = {mu.shape[-1]}")
    dtype = mu.dtype if mu.dtype in (torch.float32, torch.float64) else torch.float32
    batch, k = mu.shape[:-1], c.shape[-1]
    mu2 = mu.reshape(-1, 2).to(dtype)
    lo, hi = _bound_rows(low, high, batch, mu2)
    if k == 0:  # the clip is the projection
        action, multiplier = torch.maximum(torch.minimum(mu2, hi), lo), mu2.new_zeros(mu2.shape[0], 0)
        feasible = torch.ones(mu2.shape[0], dtype=torch.bool, device=mu.device)
    else:
        g2, c2 = g.reshape(-1, k, 2).to(dtype), c.reshape(-1, k).to(dtype)
        # The screen in the input precision: the clip or one row's projection settles most problems (a safe
        # proposal with x = mu exactly). Its tolerance covers its rounding (in float32 alone it exceeds 1e-6).
        action, multiplier, feasible = _settle(0, mu2, g2, c2, lo, hi, max(tol, 32 * torch.finfo(dtype).eps),
                                               unit=False)
        pending = (~feasible).nonzero().squeeze(1)
        if pending.numel():
            # The rest in float64: in float32 the rounding of a pair's Gram determinant exceeds the test for
            # parallel rows, so exact duplicate rows looked independent and gave a wrong action reported feasible.
            f64 = lambda t: _take(t, pending).to(torch.float64)  # noqa: E731
            lo_p, hi_p = f64(lo), f64(hi)
            if isinstance(low, (int, float)) and isinstance(high, (int, float)):
                reach = math.sqrt(2.0) * max(abs(low), abs(high))  # the largest |a| in the box
            else:
                reach = torch.maximum(lo_p.abs(), hi_p.abs()).square().sum(-1, keepdim=True).sqrt_()
            g_p, c_p, inv, violated = _unit_rows(f64(g2), f64(c2), reach)
            # (the least-violation LP stays in the input precision: the heaviest stage, verified, and float64
            # would double its time on the infeasible rows)
            x, lam, ok = _solve(f64(mu2), g_p, c_p, lo_p, hi_p, tol, screened=True, lp_dtype=dtype)
            action.index_copy_(0, pending, x.to(dtype))
            ok &= ~violated
            # back to the rows' own scale; 0 where infeasible (a violated row that cannot be acted on included)
            multiplier.index_copy_(0, pending, (lam * inv * ok.unsqueeze(1)).to(dtype))
            feasible.index_copy_(0, pending, ok)
        action = torch.maximum(torch.minimum(action, hi), lo)
    return ExactProjection(
        action.reshape(mu.shape).to(mu.dtype), multiplier.reshape(c.shape).to(mu.dtype), feasible.reshape(batch)
    )

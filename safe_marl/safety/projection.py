"""Safety-layer action corrections of Dalal et al. (2018) as batched torch maths.

Every agent's linearised constraints are ``c_k + g_k^T a <= 0`` (k = 1..K) with
``mu (*batch, d)``, ``g (*batch, K, d)`` and ``c (*batch, K)``.
"""

from __future__ import annotations

import math
from functools import lru_cache
from itertools import combinations
from typing import NamedTuple

import torch
from torch import Tensor

from safe_marl.validation import all_finite

# torch.where / masked_fill / max-with-indices are several times slower than plain
# arithmetic on CPU, so the hot path turns KKT sign tests into a score cap
# min(d2, _BIG * margin) instead of masks.
_BIG = 1e20
_TINY = 1e-30  # keeps denominators nonzero; candidates that need it are rejected anyway
_PAR = 1e-10  # sin^2 under which two rows count as parallel (float64: float32 rounding of a Gram det exceeds it)
_RHO = 1e-6  # relative size under which an LP multiplier or slope counts as degenerate
_NULL = 1e-9  # a row whose value changes over the box by at most this fraction of |c_k| cannot be acted on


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


def scalar_like(value: float, like: Tensor) -> Tensor | float:
    """``value`` as a 0-dim tensor of ``like``'s dtype and device, made once.

    A Python number in an op is wrapped into a new tensor on every call (about 2 us here, as much as the op itself
    on small tensors). The kernels read either as the same float32 or float64 scalar, so results are bitwise the
    same; other dtypes get the number (their kernels may compute in float32).
    """
    if like.dtype not in (torch.float32, torch.float64):
        return value
    return _scalar_tensor(value, like.dtype, like.device)


@lru_cache(maxsize=None)
def _scalar_tensor(value: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    with torch.inference_mode(False):  # a plain tensor, usable in and out of inference mode
        return torch.tensor(value, dtype=dtype, device=device)


@lru_cache(maxsize=None)
def _combos(n: int, r: int, device: torch.device) -> Tensor:
    """Index rows ``(r, C(n, r))`` of the r-subsets of ``range(n)`` in lexicographic order."""
    return torch.tensor(list(combinations(range(n), r)), dtype=torch.long, device=device).reshape(-1, r).t()


def _family(kind: int, m: Tensor, gt: Tensor, c: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Farthest dual-feasible KKT candidate of one family of active sets; rows laid out last.

    An active set S of independent rows gives x_S = mu - A_S^T l_S on those rows; if
    l_S >= 0, weak duality gives |x_S - mu|^2 <= |x* - mu|^2. So when x* is in the
    family, the farthest dual-feasible member is x* (and it is primal feasible); when
    it is not, that member is primal infeasible. Families: 0 = box only (= clip(mu))
    and single rows k, 1 = pairs (k, l), 2 = row k with a box edge. Ties are all x*
    in the feasible case, so averaging their multipliers stays a KKT multiplier and
    replaces a slow argmax.

    Args: kind; m ``(2, P)``; gt ``(2, K, P)``; c ``(K, P)``; lo, hi ``(2, P)``.
    Returns: ``x (2, P)``, signal multipliers ``(K, P)``, best score ``(P,)`` (> 0 iff found).
    """
    gx, gy = gt[0], gt[1]
    v = torch.addcmul(torch.addcmul(c, gx, m[0]), gy, m[1])  # c + g^T mu
    gg = torch.addcmul(gx * gx, gy, gy)
    box = torch.zeros_like(m)
    if kind == 0:
        nu_hi, nu_lo = (m - hi).clamp_min(0.0), (lo - m).clamp_min(0.0)
        sc_clip = (nu_hi + nu_lo).square().sum(0)
        lam = v / gg.clamp_min(_TINY)
        score = torch.minimum(v * lam, torch.minimum(v, gg - _TINY).mul_(_BIG))
        smax = torch.maximum(sc_clip, score.amax(0))
        h = torch.sign(smax - sc_clip).neg_().add_(1.0)  # 1 where score == smax, else 0
        count, box = h.clone(), (nu_hi - nu_lo).mul_(h)
    elif kind == 1:
        i, j = _combos(c.shape[0], 2, m.device)
        stacked = torch.stack((v, gg, gx, gy), 1)  # gathering whole leading rows is the fast copy
        vi, ggi, gxi, gyi = stacked.index_select(0, i).unbind(1)
        vj, ggj, gxj, gyj = stacked.index_select(0, j).unbind(1)
        gij = torch.addcmul(gxi * gxj, gyi, gyj)
        pp = ggi * ggj
        det2 = torch.addcmul(pp, gij, gij, value=-1.0)  # Gram determinant |g_i x g_j|^2
        ni = torch.addcmul(vi * ggj, vj, gij, value=-1.0)
        nj = torch.addcmul(vj * ggi, vi, gij, value=-1.0)
        margin = torch.minimum(torch.minimum(ni, nj), torch.add(det2, pp, alpha=-_PAR))
        det2 = det2.clamp_min_(_TINY)
        li, lj = ni.div_(det2), nj.div_(det2)
        score = torch.minimum(torch.addcmul(li * vi, lj, vj), margin.mul_(_BIG))
        smax, count = score.amax(0), 0.0
    else:  # row k meets the box edge a_e = bound, bound in (hi_e, lo_e): dims (e, side, k, P)
        gb = gt.flip(0).unsqueeze(1)
        delta = (m.unsqueeze(1) - torch.stack((hi, lo), 1)).unsqueeze(2)
        gbb = gb * gb
        w = torch.addcmul(v, gt.unsqueeze(1), delta, value=-1.0)
        lam = w / gbb.clamp_min(_TINY)
        lam_box = torch.addcmul(delta, lam, gt.unsqueeze(1), value=-1.0)
        lam_box[:, 1].neg_()  # the lower-bound row is -e_j
        margin = torch.minimum(torch.minimum(w, lam_box), torch.add(gbb, gg, alpha=-_PAR))
        score = torch.minimum(torch.addcmul(delta * delta, w, lam), margin.mul_(_BIG))
        smax, count = score.amax((0, 1, 2)), 0.0
    h = torch.sign(smax - score).neg_().add_(1.0)
    if kind == 1:
        count = count + h.sum(0)
        mult = torch.zeros_like(c).index_add_(0, i, h * li).index_add_(0, j, h * lj)
    elif kind == 2:
        count = count + h.sum((0, 1, 2))
        mult = (h * lam).sum((0, 1))
        hb = (h * lam_box).sum(2)
        box = hb[:, 0] - hb[:, 1]
    else:
        count = count + h.sum(0)
        mult = h.mul_(lam)
    mult /= count
    x = (mult * gt).sum(1).add_(box.div_(count)).neg_().add_(m)
    return x, mult, smax


def _within(x: Tensor, gt: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float, unit: bool) -> Tensor:
    """Whether ``x (2, P)`` meets the box and every row within ``tol`` in action distance.

    A row is met where ``(c + g^T x) / |g| <= tol (1 + (|c| + |g_1 x_1| + |g_2 x_2|) / |g|)`` (the terms bound its
    rounding): scaling a row by any positive factor changes nothing. ``unit``: the rows are unit rows (or
    ``0^T x - 1``) from :func:`_unit_rows`, so ``|g| = 1`` is not computed.
    """
    t = gt * x.unsqueeze(1)
    # an underflow of the norm only makes the test stricter
    norm = 1.0 if unit else torch.addcmul(gt[0] * gt[0], gt[1], gt[1]).sqrt_()
    excess = (c + t[0] + t[1]) - tol * (c.abs() + t[0].abs() + t[1].abs() + norm)
    box = torch.maximum(x - hi - tol * (1.0 + hi.abs()), lo - x - tol * (1.0 + lo.abs()))
    return torch.maximum(excess.amax(0), box.amax(0)) <= 0  # float max: bool reductions are slow


def _enumerate(mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float) -> tuple[Tensor, ...]:
    """Nearest feasible point among all active sets of at most two rows (slow, robust path).

    The rows ``b + A a <= 0`` are the K signal rows and the box rows ``+-a_j <= +-bound``.

    Args: mu ``(P, 2)``, g ``(P, K, 2)``, c ``(P, K)``, lo/hi ``(P or 1, 2)``.
    Returns: ``x (P, 2)``, signal multipliers ``(P, K)``, found ``(P,)``.
    """
    p, k = c.shape
    eye = torch.eye(2, dtype=mu.dtype, device=mu.device).expand(p, 2, 2)
    a, b = torch.cat((g, eye, -eye), 1), torch.cat((c, -hi.expand_as(mu), lo.expand_as(mu)), 1)
    ax, ay, m0, m1 = a[..., 0], a[..., 1], mu[:, :1], mu[:, 1:]
    i, j = _combos(b.shape[1], 2, mu.device)
    aa = ax * ax + ay * ay
    lam_s = (b + ax * m0 + ay * m1) / aa.clamp_min(_TINY)
    axi, ayi, bi, axj, ayj, bj = ax[:, i], ay[:, i], b[:, i], ax[:, j], ay[:, j], b[:, j]
    det = axi * ayj - ayi * axj
    ok_p = det * det > _PAR * aa[:, i] * aa[:, j]
    det = torch.where(ok_p, det, 1.0)
    xp0, xp1 = (bj * ayi - bi * ayj) / det, (bi * axj - bj * axi) / det
    r0, r1 = m0 - xp0, m1 - xp1  # l_i a_i + l_j a_j = mu - x gives the pair's multipliers
    x0 = torch.cat((m0, m0 - lam_s * ax, xp0), 1)  # (P, C): mu, single rows, pairs
    x1 = torch.cat((m1, m1 - lam_s * ay, xp1), 1)
    tx, ty = ax.unsqueeze(1) * x0.unsqueeze(2), ay.unsqueeze(1) * x1.unsqueeze(2)  # (P, C, M)
    res, scale = b.unsqueeze(1) + tx + ty, b.abs().unsqueeze(1) + tx.abs() + ty.abs()
    valid = torch.cat((torch.ones_like(m0, dtype=torch.bool), aa > _TINY, ok_p), 1)
    feas = valid & (res <= tol * (1.0 + scale)).all(-1)
    best = torch.where(feas, (x0 - m0).square() + (x1 - m1).square(), torch.inf).argmin(1, keepdim=True)
    none = torch.full_like(i[:1], b.shape[1])  # a dummy row past the signal and box rows
    rows1 = torch.cat((none, torch.arange(b.shape[1], device=mu.device), i)).expand(p, -1).gather(1, best)
    rows2 = torch.cat((none.expand(1 + b.shape[1]), j)).expand(p, -1).gather(1, best)
    lam1 = torch.cat((torch.zeros_like(m0), lam_s, (r0 * ayj - r1 * axj) / det), 1).gather(1, best)
    lam2 = torch.cat((torch.zeros_like(m0).expand(p, 1 + b.shape[1]), (axi * r1 - ayi * r0) / det), 1).gather(1, best)
    lam = torch.zeros(p, b.shape[1] + 1, dtype=mu.dtype, device=mu.device).scatter_(1, rows1, lam1)
    lam.scatter_add_(1, rows2, lam2)
    x = torch.cat((x0.gather(1, best), x1.gather(1, best)), 1)
    return x, lam[:, :k].clamp_min(0.0), feas.any(1)


@lru_cache(maxsize=None)
def _triples(k: int, device: torch.device) -> tuple[Tensor, ...]:
    """Triples (i, j, l) of levels and the indices of the pairs (i, j), (i, l), (j, l) in ``_combos``."""
    pair = {p: n for n, p in enumerate(combinations(range(k), 2))}
    rows = [(i, j, l, pair[i, j], pair[i, l], pair[j, l]) for i, j, l in combinations(range(k), 3)]
    return tuple(torch.tensor(rows, dtype=torch.long, device=device).reshape(-1, 6).t())


def _lp_dual(gt: Tensor, c: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Least-violation point via the dual of ``min_{lo <= a <= hi} max_k (c_k + g_k^T a)``.

    With ``a = mid + half * b``, ``b in [-1, 1]^2``, the levels are ``s_k + h_k^T b`` and the dual
    is ``max_{y in simplex} y^T s - |sum_k y_k h_k|_1``; its basic solutions use one level
    (vertex: the corner ``b = -sign(h_k)``), two levels with ``(sum y h)_o = 0`` (a box edge)
    or three with ``sum y h = 0`` (an interior vertex). Each is a lower bound, so the best
    is the LP value; ties are averaged (hit weights avoid a slow argmax).

    Args: gt ``(2, K, P)``, c ``(K, P)``, lo/hi ``(2, P)``.
    Returns: ``a (2, P)``, value ``(P,)``, and whether ``a`` is clearly the only least-violating point.
    """
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    h = gt * half.unsqueeze(1)
    s = torch.addcmul(torch.addcmul(c, gt[0], mid[0]), gt[1], mid[1])
    ha = h.abs()
    scale = _RHO * ha.sum(0).amax(0)  # degenerate below this slope

    def valued(q: Tensor, margin: Tensor) -> Tensor:  # q where margin > 0, else -_BIG
        ok = torch.sign(margin.clamp_min(0.0))
        return torch.addcmul((ok - 1.0) * _BIG, torch.nan_to_num(q, nan=0.0, posinf=0.0, neginf=0.0), ok)

    def clear(margin: Tensor) -> Tensor:  # 1 where margin > 0, else 0
        return torch.sign(margin.clamp_min(0.0))

    # (score, points, points on the bound, 1 where the basis is clearly nondegenerate: its vertex
    # is then the only least-violating point)
    groups = [(s - ha.sum(0), -h.sign(), None, clear(torch.minimum(ha[0], ha[1]) - scale))]
    i, j = _combos(c.shape[0], 2, c.device)
    hk = h.transpose(0, 1).contiguous()  # (K, 2, P): gathering whole leading rows is the fast copy
    hik, hjk = hk.index_select(0, i), hk.index_select(0, j)
    dhk = hik - hjk
    hi_, hj, dh = hik.transpose(0, 1), hjk.transpose(0, 1), dhk.transpose(0, 1)  # (o, pair, P): o free
    si, sj = s.index_select(0, i), s.index_select(0, j)
    dhe = dh.flip(0)
    yk = torch.nan_to_num(hj / dh, nan=0.0, posinf=0.0, neginf=0.0).neg_()  # y_l = 1 - y_k
    h_e = torch.addcmul(hj.flip(0), yk, dhe)
    b_e = -h_e.sign()
    q = torch.addcmul(sj, yk, si - sj).sub_(h_e.abs())
    b_o = torch.nan_to_num(torch.addcmul(sj - si, dhe, b_e, value=-1.0).div_(dh), nan=0.0)
    margin = torch.minimum(-hj * dh, hi_ * dh)  # y_k > 0 and y_l > 0
    strict = clear(torch.minimum(yk, 1.0 - yk) - _RHO) * clear(h_e.abs() - scale)
    groups.append((valued(q, margin), b_o, b_e, strict))
    i, j, l, pij, pil, pjl = _triples(c.shape[0], c.device)
    cross = hi_[0] * hj[1] - hi_[1] * hj[0]
    ni, nj, nl = cross.index_select(0, pjl), -cross.index_select(0, pil), cross.index_select(0, pij)
    det = ni + nj + nl  # ni / det etc. are the barycentric weights y of the origin
    q = (ni * s.index_select(0, i) + nj * s.index_select(0, j) + nl * s.index_select(0, l)) / det
    margin = torch.minimum(torch.minimum(ni * det, nj * det), nl * det)
    u, w = dhk.index_select(0, pij).transpose(0, 1), dhk.index_select(0, pil).transpose(0, 1)  # h_i - h_j, h_i - h_l
    r1, r2 = (sj - si).index_select(0, pij), (sj - si).index_select(0, pil)  # u^T b = r1, w^T b = r2
    b = torch.nan_to_num(torch.stack((r1 * w[1] - r2 * u[1], u[0] * r2 - w[0] * r1)) / det, nan=0.0)
    groups.append((valued(q, margin), b, None, clear(margin - _RHO * det * det)))
    best = torch.stack([group[0].flatten(0, -2).amax(0) for group in groups if group[0].numel()]).amax(0)
    x, count, alone = best.new_zeros(2, best.shape[0]), 0.0, 0.0
    for score, pts, pts_e, strict in groups:
        hit = torch.sign(best - score).neg_().add_(1.0)
        x += (hit * pts).sum(-2) if pts_e is None else ((hit * pts).sum(1) + (hit * pts_e).sum(1).flip(0))
        dims = tuple(range(hit.dim() - 1))
        count, alone = count + hit.sum(dims), alone + (hit * strict).sum(dims)
    x = torch.addcmul(mid, half, x / count).clamp_(-1e30, 1e30)
    return torch.minimum(torch.maximum(x, lo), hi), best, (count == 1) & (alone == 1)


def _bounds(low: float | Tensor, high: float | Tensor, batch: torch.Size, ref: Tensor) -> tuple[Tensor, Tensor]:
    """Validated bounds as ``(1, 2)`` when shared by all rows, else ``(n, 2)``."""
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


def _take(t: Tensor, rows: Tensor | None) -> Tensor:
    """The problems ``rows`` of ``t``; bounds shared by every problem (``(1, 2)``) stay as they are."""
    return t if rows is None or t.shape[0] == 1 else t.index_select(0, rows)


def _settle(kind: int, mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float,
            rows: Tensor | None = None, unit: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """One family (:func:`_family`) on the problems ``rows`` (all: ``None``) of flat rows, as in :func:`_solve`.

    Returns ``x (P, 2)``, multipliers ``(P, K)`` and where ``x`` is the KKT point ``(P,)``; ``unit`` as
    :func:`_within`.
    """
    gt = _take(g, rows).permute(2, 1, 0).contiguous()
    mt, ct, lt, ht = _take(mu, rows).t(), _take(c, rows).t().contiguous(), _take(lo, rows).t(), _take(hi, rows).t()
    x, lam, smax = _family(kind, mt, gt, ct, lt, ht)
    return x.t(), lam.t(), _within(x, gt, ct, lt, ht, tol, unit) & ((smax > 0) | (kind == 0))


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

    A row whose value changes over the box by at most ``_NULL |c_k|`` (``|g_k| max|a| <= _NULL |c_k|``, e.g.
    ``g_k = 0``) cannot be acted on: it becomes ``0^T a - 1 <= 0`` (never active), and if it is violated
    (``c_k > 0``) its problem is infeasible whatever the action.

    Args: ``reach`` the largest ``|a|`` in the box, a float or ``(n or 1, 1)``.
    Returns ``(g_unit (n, K, 2), c_unit (n, K), 1 / |g_k|`` (0 where left out) ``(n, K), violated (n,))``.
    """
    norm = torch.addcmul(g[..., 0] * g[..., 0], g[..., 1], g[..., 1]).sqrt_()  # float64: 0 only below ~1e-154
    live = norm * reach > _NULL * c.abs()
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
    lo, hi = _bounds(low, high, batch, mu2)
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

"""Candidate active sets of the 2-D exact QP (:func:`~safe_marl.safety.projection.exact_correction`).

Each problem has ``mu (2,)``, rows ``c_k + g_k^T a <= 0`` (k = 1..K) and the box ``lo <= a <= hi``. A *family*
is a kind of active set (box only and single rows, pairs of rows, a row with a box edge): :func:`_family` builds
every member of one family for every problem at once, rows laid out last, and picks its farthest dual-feasible
candidate; :func:`_within` checks that candidate's primal feasibility; :func:`_settle` runs both on chosen
problems. :func:`_enumerate` is the slow robust path over all active sets of at most two rows. The staging of the
families is :func:`~safe_marl.safety.projection._solve`.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import torch
from torch import Tensor

# torch.where / masked_fill / max-with-indices are several times slower than plain
# arithmetic on CPU, so the hot path turns KKT sign tests into a score cap
# min(d2, _BIG * margin) instead of masks.
_BIG = 1e20
_TINY = 1e-30  # keeps denominators nonzero; candidates that need it are rejected anyway
_PAR = 1e-10  # sin^2 under which two rows count as parallel (float64: float32 rounding of a Gram det exceeds it)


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
    ``0^T x - 1``) from :func:`~safe_marl.safety.projection._unit_rows`, so ``|g| = 1`` is not computed.
    """
    t = gt * x.unsqueeze(1)
    # an underflow of the norm only makes the test stricter
    norm = 1.0 if unit else torch.addcmul(gt[0] * gt[0], gt[1], gt[1]).sqrt_()
    excess = (c + t[0] + t[1]) - tol * (c.abs() + t[0].abs() + t[1].abs() + norm)
    box = torch.maximum(x - hi - tol * (1.0 + hi.abs()), lo - x - tol * (1.0 + lo.abs()))
    return torch.maximum(excess.amax(0), box.amax(0)) <= 0  # float max: bool reductions are slow


def _take(t: Tensor, rows: Tensor | None) -> Tensor:
    """The problems ``rows`` of ``t``; bounds shared by every problem (``(1, 2)``) stay as they are."""
    return t if rows is None or t.shape[0] == 1 else t.index_select(0, rows)


def _settle(kind: int, mu: Tensor, g: Tensor, c: Tensor, lo: Tensor, hi: Tensor, tol: float,
            rows: Tensor | None = None, unit: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """One family (:func:`_family`) on the problems ``rows`` (all: ``None``) of flat rows, as in
    :func:`~safe_marl.safety.projection._solve`.

    Returns ``x (P, 2)``, multipliers ``(P, K)`` and where ``x`` is the KKT point ``(P,)``; ``unit`` as
    :func:`_within`.
    """
    gt = _take(g, rows).permute(2, 1, 0).contiguous()
    mt, ct, lt, ht = _take(mu, rows).t(), _take(c, rows).t().contiguous(), _take(lo, rows).t(), _take(hi, rows).t()
    x, lam, smax = _family(kind, mt, gt, ct, lt, ht)
    return x.t(), lam.t(), _within(x, gt, ct, lt, ht, tol, unit) & ((smax > 0) | (kind == 0))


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

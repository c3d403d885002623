"""The least-violation point of an infeasible 2-D problem, by the dual of a small LP.

Used by :func:`~safe_marl.safety.projection._solve` where no action meets every row: ``gt (2, K, P)``,
``c (K, P)``, bounds ``(2, P)``, problems laid out last.
"""

from __future__ import annotations

from functools import lru_cache
from itertools import combinations

import torch
from torch import Tensor

from safe_marl.safety._exact_families import _BIG, _combos

_RHO = 1e-6  # relative size under which an LP multiplier or slope counts as degenerate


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

"""The soft problem of the joint projection, by projected Newton (step 3 of :mod:`safe_marl.safety.joint`).

``a_soft = argmin_{lo <= a <= hi} ||a - mu||^2 / 2 + sum_k (w_k / 2) max(0, c_k + G_k a)^2`` on rows normalised to
``|G_k| = 1``, batch-first float64: ``mu (P, n)``, ``g (P, m, n)``, ``c (P, m)``, ``w (P, m)``, bounds ``(P, n)``
or ``(1, n)``. The objective is piecewise quadratic and strictly convex, so Newton normally ends on its exact
minimiser.
"""

from __future__ import annotations

import torch
from torch import Tensor

_STEPS = torch.tensor([2.0**-i for i in range(30)], dtype=torch.float64)  # Armijo step sizes, tried at once
_SIGMA = 1e-4  # Armijo's sufficient-decrease fraction
_NEWTON_ITERS = 200  # a stage ends early where Newton has converged; a few learned-like problems crawl to ~200
_CONTINUATION = (1e-6, 1e-4, 1e-2, 1.0)


def _objective(a: Tensor, mu: Tensor, g: Tensor, c: Tensor, w: Tensor) -> Tensor:
    """Soft objective of candidates ``a (P, T, n)`` -> ``(P, T)`` (rows normalised, ``g (P, m, n)``)."""
    r = (c.unsqueeze(1) + a @ g.transpose(1, 2)).clamp_min(0.0)
    return 0.5 * ((a - mu.unsqueeze(1)).square().sum(-1) + (w.unsqueeze(1) * r.square()).sum(-1))


def _soft_newton(mu: Tensor, g: Tensor, c: Tensor, w: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """The soft problem's minimiser ``(P, n)`` on flat float64 rows ``mu (P, n)``, ``g (P, m, n)``, ``c (P, m)``
    (rows normalised), weights ``w (P, m)`` and bounds ``lo, hi (P, n)`` or ``(1, n)``.

    The weights rise from ``1e-6 w`` to ``w`` in factors of 100, each stage warm-started from the last: with the
    full weights at once, Newton steps from ``clip(mu)`` cross many kinks and Armijo crawls.
    """
    a = torch.minimum(torch.maximum(mu, lo), hi)
    for scale in _CONTINUATION:
        a = _newton(a, mu, g, c, w * scale, lo, hi)
    return a


def _newton(a: Tensor, mu: Tensor, g: Tensor, c: Tensor, w: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Projected Newton with a batched Armijo search along the projection arc, from ``a (P, n)``; arguments as
    :func:`_soft_newton`. Returns the end point ``(P, n)`` (a problem stops once a step no longer moves it)."""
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

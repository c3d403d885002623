"""The dual active-set method of Goldfarb and Idnani for the joint QP: the finite last resort of step 4 of
:mod:`safe_marl.safety.joint`, batch-last."""

from __future__ import annotations

import torch
from torch import Tensor

from safe_marl.safety._joint_active_set import _project, _rows_at
from safe_marl.safety.tensors import scalar_like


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

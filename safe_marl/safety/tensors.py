"""Small tensor helpers shared by the safety solvers (:mod:`~safe_marl.safety.projection`,
:mod:`~safe_marl.safety.joint`)."""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import torch
from torch import Tensor

NULL_ROW = 1e-9  # a constraint row whose value changes over the action box by at most this fraction of |c_k| cannot
# be acted on (both solvers judge it so: projection.py per agent, joint.py over the joint action)


def scalar_like(value: float, like: Tensor) -> Tensor | float:
    """``value`` as a 0-dim tensor of ``like``'s dtype and device, made once.

    A Python number in an op is wrapped into a new tensor on every call, as much as the op itself on small tensors
    (``python scripts/bench_micro.py``). The kernels read either as the same float32 or float64 scalar, so results are bitwise the
    same; other dtypes get the number (their kernels may compute in float32).
    """
    if like.dtype not in (torch.float32, torch.float64):
        return value
    return _scalar_tensor(value, like.dtype, like.device)


@lru_cache(maxsize=None)
def _scalar_tensor(value: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    with torch.inference_mode(False):  # a plain tensor, usable in and out of inference mode
        return torch.tensor(value, dtype=dtype, device=device)


def action_bounds(low: float | Sequence[float] | Tensor, high: float | Sequence[float] | Tensor
                  ) -> tuple[float, float] | tuple[Tensor, Tensor]:
    """A layer's action bounds: two floats where every dim shares them (the solvers' fast path, bitwise what a
    float bound gave before per-dim bounds), else two ``(A,)`` float32 tensors.

    Raises:
        ValueError: non-finite bounds, bounds of different sizes, or ``low > high``.
    """
    lo, hi = (torch.as_tensor(b, dtype=torch.float32).reshape(-1) for b in (low, high))
    if lo.shape != hi.shape or not bool(torch.isfinite(lo).all() & torch.isfinite(hi).all()):
        raise ValueError(f"action bounds must be finite and of one size, got low {lo.tolist()}, high {hi.tolist()}")
    if bool((lo > hi).any()):
        raise ValueError(f"action bounds have low > high: {lo.tolist()} vs {hi.tolist()}")
    if bool((lo == lo[0]).all() & (hi == hi[0]).all()):
        return float(lo[0]), float(hi[0])
    return lo, hi

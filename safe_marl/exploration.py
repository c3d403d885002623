"""The exploration of the collector's policy, written once: the thesis's uniform start actions and the additive
Gaussian noise. Both the lean step path (:mod:`safe_marl.stepping`) and the TensorDict policy modules
(:mod:`safe_marl.algorithms.modules`) call these, so the two policies draw the same numbers from torch's global
RNG in the same order by construction.
"""

from __future__ import annotations

import torch
from torch import Tensor


def uniform_actions(shape: tuple[int, ...], low: float | Tensor, span: float | Tensor,
                    device: torch.device | str | None = None) -> Tensor:
    """``low + span U(0, 1)`` of ``shape`` (``span = high - low``; scalars or 0-dim tensors, made once by a caller
    on a hot path: a Python number is wrapped into a new tensor on every call)."""
    return torch.rand(shape, device=device).mul_(span).add_(low)


def gaussian_exploration(mu: Tensor, std: float | Tensor, low: Tensor, high: Tensor) -> Tensor:
    """``clip(mu + std N(0, 1), low, high)``: ``mu`` ``(*batch, N, 2)``, ``low``/``high`` broadcastable to it."""
    return torch.clamp(torch.randn(mu.shape, device=mu.device).mul_(std).add_(mu), low, high)

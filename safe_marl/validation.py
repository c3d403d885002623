"""Checks shared by the settings classes: a bad value raises ValueError naming the key and the value."""

from __future__ import annotations

import torch
from torch import Tensor

# A 0-dim CPU tensor is a scalar operand on any device and never promotes a floating dtype; a Python 0 would be
# wrapped into a new tensor on every call (~5 us of the ~12 us this check took at one env).
_ZERO = torch.zeros(())


def all_finite(x: Tensor) -> bool:
    """Whether every entry of ``x`` is finite, in one cheap pass.

    ``x * 0`` is 0 for finite entries and NaN for inf/NaN, so its sum is 0 exactly when ``x`` is finite; unlike
    ``x.sum()`` it cannot overflow. Three ops, ~20x cheaper than ``isfinite(x).all()`` on the CPU (``isfinite``
    itself is several ops, so the test is a Python ``== 0`` on the sum).
    """
    return (x.detach() if x.requires_grad else x).mul(_ZERO).sum().item() == 0


def require_int(name: str, value, minimum: int = 1) -> None:
    """``value`` must be an integer (not a bool) ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def require_positive(name: str, value) -> None:
    """``value`` must be a number ``> 0``."""
    try:
        ok = float(value) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be > 0, got {value!r}")

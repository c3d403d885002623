"""Checks shared by the settings classes: a bad value raises ValueError naming the key and the value."""

from __future__ import annotations

import math

import torch
from torch import Tensor

# A 0-dim CPU tensor is a scalar operand on any device and never promotes a floating dtype; a Python 0 would be
# wrapped into a new tensor on every call (about half of this check's cost at one env).
_ZERO = torch.zeros(())


def all_finite(x: Tensor) -> bool:
    """Whether every entry of ``x`` is finite, in one cheap pass.

    ``x * 0`` is 0 for finite entries and NaN for inf/NaN, so its sum is 0 exactly when ``x`` is finite; unlike
    ``x.sum()`` it cannot overflow. Three ops, ~20x cheaper than ``isfinite(x).all()`` on the CPU (``isfinite``
    itself is several ops, so the test is a Python ``== 0`` on the sum).
    """
    return (x.detach() if x.requires_grad else x).mul(_ZERO).sum().item() == 0


# Seeds are kept to numpy's range: every seed a run derives from one (seed + 1 for the eval env, seed + 10_000 +
# epoch for each evaluation) then stays far inside the 64 bits torch's generators take.
SEED_MAX = 2**32 - 1


def require_int(name: str, value, minimum: int = 1, maximum: int | None = None) -> None:
    """``value`` must be an integer (not a bool) ``>= minimum`` (and ``<= maximum``)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum or (
            maximum is not None and value > maximum):
        allowed = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")


def require_seed(name: str, value) -> None:
    """``value`` must be a seed, an integer in ``[0, SEED_MAX]``."""
    require_int(name, value, 0, SEED_MAX)


def require_real(name: str, value, low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
                 high_open: bool = False) -> float:
    """``value`` must be a finite real number (not a bool or a string) in the interval from ``low`` to ``high``,
    each end closed unless ``*_open``; returns it as a float. The message names the key, the allowed range
    and the value."""
    number = math.nan
    if not isinstance(value, (bool, str)):
        try:
            number = float(value)
        except (TypeError, ValueError, OverflowError):
            pass
    ok = math.isfinite(number) and (number > low if low_open else number >= low) and (
        number < high if high_open else number <= high)
    if not ok:
        raise ValueError(f"{name} must be a finite number {_range(low, high, low_open, high_open)}, got {value!r}")
    return number


def _range(low: float, high: float, low_open: bool, high_open: bool) -> str:
    if math.isinf(high):
        return f"{'>' if low_open else '>='} {low:g}"
    if math.isinf(low):
        return f"{'<' if high_open else '<='} {high:g}"
    return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def require_positive(name: str, value) -> float:
    """``value`` must be a finite number ``> 0`` (a ratio); inf and NaN are refused."""
    return require_real(name, value, 0.0, low_open=True)


def require_lr(name: str, value) -> float:
    """``value`` must be an Adam learning rate in ``(0, 1]``. Adam moves every weight by about ``lr`` per step,
    so a larger one (1e30 passes ``> 0``) turns the weights to inf/NaN within a few updates, and the run
    then fails far from its cause, on a non-finite action."""
    return require_at_most(name, require_positive(name, value), 1.0, "an Adam learning rate, in (0, 1]")


def require_at_most(name: str, number: float, maximum: float, why: str) -> float:
    """``number`` (already checked finite) must be ``<= maximum``; ``why`` names the range and its reason."""
    if number > maximum:
        raise ValueError(f"{name} must be at most {maximum:g} ({why}), got {number!r}")
    return number


def require_sizes(name: str, value) -> tuple[int, ...]:
    """``value`` must be a non-empty list of layer widths, each an integer ``>= 1``; returns it as a tuple."""
    sizes = None
    if not isinstance(value, (str, bytes)):
        try:
            sizes = tuple(value)
        except TypeError:
            pass
    if not sizes or any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in sizes):
        shown = list(sizes) if sizes is not None else value
        raise ValueError(f"{name} must be a non-empty list of integers >= 1 (layer widths), got {shown!r}")
    return sizes


def require_flag(name: str, value) -> bool:
    """``value`` must be a bool (``true``/``false`` on the command line)."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")  # noqa: TRY004 - a user error, one line
    return value


def require_choice(name: str, value, allowed: tuple[str, ...]) -> str:
    """``value`` must be one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; allowed: {', '.join(map(repr, allowed))}")
    return value

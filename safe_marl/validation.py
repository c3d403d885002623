"""Checks shared by the settings classes: a bad value raises ValueError naming the key and the value."""

from __future__ import annotations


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

"""Aggregates over seeds: the interquartile mean and its percentile-bootstrap interval (rliable's, for one task)."""

from __future__ import annotations

import math

import numpy as np


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the values left after cutting ``floor(n / 4)`` from each end."""
    x = np.sort(np.asarray(values, dtype=float)[~np.isnan(values)])
    if not len(x):
        return math.nan
    cut = len(x) // 4
    return float(x[cut: len(x) - cut].mean())


def iqm_ci(values, confidence: float = 0.95, resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """IQM and a percentile-bootstrap interval over seeds (resampled within the cell: the stratified bootstrap
    of rliable for one task). Percentiles of resampled IQMs stay inside the observed values' range, so a count's
    interval never goes below 0 and a share's never above 1."""
    x = np.asarray(values, dtype=float)
    x = x[~np.isnan(x)]
    if len(x) < 2:
        point = iqm(x)
        return point, point, point
    rng = np.random.default_rng(seed)
    picks = x[rng.integers(0, len(x), size=(resamples, len(x)))]
    boot = np.array([iqm(row) for row in picks])
    alpha = (1 - confidence) / 2
    low, high = np.quantile(boot, [alpha, 1 - alpha])
    return iqm(x), float(low), float(high)


def ci_text(values, digits: str = ".3g", percent: bool = False) -> str:
    point, low, high = iqm_ci(values)
    if math.isnan(point):
        return "–"
    if percent:
        return f"{point:.1%} [{low:.1%}, {high:.1%}]"
    return f"{point:{digits}} [{low:{digits}}, {high:{digits}}]"

"""The constraint models' quality over runs: each run's pre-training record ``safety/quality/...``, per group.

A training run with a learned safety model logs, once after pre-training (``epoch = -1``), per signal ``k``
the sign accuracy and cosine against the exact gradients, the model's MSE of the next-step signal and three
references (:mod:`safe_marl.safety.quality`). Signals ``0..3`` are the box rows, the others separation rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from safe_marl.report.runs import Run
from safe_marl.safety.quality import N_BOX_SIGNALS, PREFIX

FIELDS = ("sign_accuracy", "cosine", "mse", "best_mse", "zero_mse", "converged")


def run_quality(run: Run) -> dict[str, dict[int, float]] | None:
    """``{field: {signal: value}}`` from the run's quality record, ``None`` when it has none."""
    record = next((r for r in run.records if f"{PREFIX}/unconverged_heads" in r), None)
    if record is None:
        return None
    out: dict[str, dict[int, float]] = {f: {} for f in FIELDS}
    for key, value in record.items():
        if not key.startswith(PREFIX + "/") or "/signal_" not in key:
            continue
        name, signal = key[len(PREFIX) + 1:].rsplit("/signal_", 1)
        if name in out:
            out[name][int(signal)] = float(value)
    out["unconverged_heads"] = {0: float(record[f"{PREFIX}/unconverged_heads"])}
    return out


@dataclass(frozen=True)
class QualityRow:
    """Means over seeds (and over the signals of a kind) of one group of runs; ``*_min`` the worst head."""

    seeds: int
    box_sign: float
    box_sign_min: float
    box_cosine: float
    separation_sign: float
    separation_sign_min: float
    separation_cosine: float
    mse: float        # sum over signals of the model's MSE, mean over seeds
    best_mse: float   # the same for the best this kind of model can reach
    zero_mse: float   # and for g = 0 (predicting c(s') = c(s))
    unconverged: float  # identifiable heads below the convergence thresholds, mean per run
    identifiable: float  # identifiable heads per run


def _stat(values: list[float], reduce=np.mean) -> float:
    values = [v for v in values if not math.isnan(v)]
    return float(reduce(values)) if values else math.nan


def quality_row(runs: list[Run]) -> QualityRow | None:
    """Aggregate the quality records of ``runs`` (``None`` when none of them has one, e.g. ``none``/analytic)."""
    records = [q for q in map(run_quality, runs) if q is not None]
    if not records:
        return None

    def per_kind(field: str, box: bool) -> list[float]:
        return [v for q in records for k, v in q[field].items() if (k < N_BOX_SIGNALS) == box]

    def summed(field: str) -> float:
        return _stat([sum(q[field].values()) for q in records if q[field]])

    return QualityRow(
        seeds=len(records),
        box_sign=_stat(per_kind("sign_accuracy", True)), box_sign_min=_stat(per_kind("sign_accuracy", True), np.min),
        box_cosine=_stat(per_kind("cosine", True)),
        separation_sign=_stat(per_kind("sign_accuracy", False)),
        separation_sign_min=_stat(per_kind("sign_accuracy", False), np.min),
        separation_cosine=_stat(per_kind("cosine", False)),
        mse=summed("mse"), best_mse=summed("best_mse"), zero_mse=summed("zero_mse"),
        unconverged=_stat([q["unconverged_heads"][0] for q in records]),
        identifiable=_stat([float(len(q["converged"])) for q in records]),
    )


def _f(x: float, digits: int = 3) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}g}"


def quality_table(groups: dict[str, dict[tuple[int, str], list[Run]]], label) -> list[str]:
    """Markdown table, one row per (variant, agents, setting) whose runs logged a quality record.

    Args:
        groups: variant -> ``(agents, setting)`` -> runs.
        label: ``(setting, agents) -> str``, the setting's display name.
    """
    lines = ["| variant | agents | setting | seeds | box heads: sign accuracy (worst) | box cosine | "
             "separation heads: sign accuracy (worst) | separation cosine | MSE: model / best / g=0 | "
             "unconverged heads per run |", "|---" * 10 + "|"]
    for name, by_setting in groups.items():
        for (agents, setting), runs in by_setting.items():
            row = quality_row(runs)
            if row is None:
                continue
            lines.append(
                f"| {name} | {agents} | {label(setting, agents)} | {row.seeds} | {_f(row.box_sign)} "
                f"({_f(row.box_sign_min)}) | {_f(row.box_cosine)} | {_f(row.separation_sign)} "
                f"({_f(row.separation_sign_min)}) | {_f(row.separation_cosine)} | {_f(row.mse)} / "
                f"{_f(row.best_mse)} / {_f(row.zero_mse)} | {_f(row.unconverged, 2)} of {_f(row.identifiable, 2)} |")
    return lines if len(lines) > 2 else []

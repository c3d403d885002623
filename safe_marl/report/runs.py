"""Runs as the report sees them: ``run.json`` + ``metrics.jsonl``, aligned series, EMA, leaders."""

from __future__ import annotations

import json
import math
import os
import warnings
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safe_marl.training.logging import METRICS_FILE, read_metrics

@dataclass
class Run:
    """One training run: its settings (``run.json``) and its metric records."""

    path: Path
    info: dict
    records: list[dict] = field(repr=False)

    @property
    def setting(self) -> str:
        return str(self.info["safety"])

    @property
    def agents(self) -> int:
        return int(self.info["agents"])

    @property
    def seed(self) -> int:
        return int(self.info["seed"])

    def series(self, key: str, phase: str = "train") -> tuple[np.ndarray, np.ndarray]:
        """``(steps, values)`` of ``key`` over training (``epoch >= 0``), NaN where a record lacks it.

        ``phase="train"`` takes the train records (those with ``train/updates``), ``"eval"`` the eval records.
        """
        marker = "train/updates" if phase == "train" else "eval/violations"
        rows = [r for r in self.records if r.get("epoch", 0) >= 0 and marker in r]
        steps = np.array([r["step"] for r in rows], dtype=float)
        values = np.array([r.get(key, math.nan) for r in rows], dtype=float)
        return steps, values

    def final(self, key: str) -> float:
        """The last recorded value of ``key`` (NaN if never recorded)."""
        for r in reversed(self.records):
            if key in r:
                return float(r[key])
        return math.nan

    def final_step(self) -> float:
        """The last recorded step (frames collected), NaN without records."""
        return float(self.records[-1]["step"]) if self.records else math.nan

    @property
    def length(self) -> tuple[int, int] | None:
        """The protocol length the run was started for, ``(train.epochs, train.steps_per_epoch)`` from its
        ``run.json``; ``None`` where it records no train settings."""
        train = (self.info.get("config") or {}).get("train") or {}
        try:
            return int(train["epochs"]), int(train["steps_per_epoch"])
        except (KeyError, TypeError, ValueError):
            return None

    def epochs_done(self) -> int | None:
        """Epochs whose steps were all collected by the last record (the trainer logs each epoch's end at
        ``step >= (epoch + 1) steps_per_epoch``), at most ``train.epochs``; ``None`` without a :attr:`length`."""
        if self.length is None:
            return None
        epochs, steps_per_epoch = self.length
        done = [int(r["epoch"]) + 1 for r in self.records
                if r.get("epoch", -1) >= 0 and r.get("step", 0) >= (r["epoch"] + 1) * steps_per_epoch]
        return min(max(done, default=0), epochs)

    @property
    def finished(self) -> bool:
        """Every recorded epoch done (a run without a :attr:`length` counts as finished: nothing says otherwise)."""
        done = self.epochs_done()
        return done is None or done >= self.length[0]

    def leader(self) -> int:
        """The agent with the highest mean training episode reward over the run."""
        means = [np.nanmean(self.series(f"train/episode_reward/agent_{i}")[1]) for i in range(self.agents)]
        return int(np.nanargmax(means)) if not all(np.isnan(means)) else 0

    def ranked(self, prefix: str, phase: str = "train") -> list[np.ndarray]:
        """``prefix + agent_i`` series ordered leader first, then the others by index."""
        lead = self.leader()
        order = [lead] + [i for i in range(self.agents) if i != lead]
        return [self.series(f"{prefix}agent_{i}", phase)[1] for i in order]


def find_runs(paths: list[str | os.PathLike]) -> list[Run]:
    """Every run under ``paths`` (a run directory or any folder above run directories)."""
    runs = []
    for root in map(Path, paths):
        if not root.exists():
            raise FileNotFoundError(f"run directory {str(root)!r} does not exist")
        for metrics in sorted(root.rglob(METRICS_FILE)):
            info_file = metrics.parent / "run.json"
            if info_file.is_file() and metrics.parent.parent.name != "checkpoints" and "checkpoints" not in metrics.parts:
                runs.append(Run(metrics.parent, json.loads(info_file.read_text()), read_metrics(metrics.parent)))
    if not runs:
        raise ValueError(f"no runs (run.json + {METRICS_FILE}) under {', '.join(map(str, paths))}")
    return runs


def length_text(length: tuple[int, int] | None) -> str:
    """``"10 epochs x 6000 steps"`` (``train.epochs x train.steps_per_epoch``), or ``"unknown length"``."""
    if length is None:
        return "unknown length (run.json records no train settings)"
    epochs, steps = length
    return f"{epochs} epoch{'s' * (epochs != 1)} x {steps} steps"


def finished_runs(runs: list[Run]) -> tuple[list[Run], list[str]]:
    """The finished runs, and one line for each unfinished one left out (path, epochs done of how many).

    An unfinished run (killed, or still running) beside finished ones would enter the means with a shorter
    curve and fewer failures; it is left out rather than mixed in.
    """
    kept, left_out = [], []
    for run in runs:
        if run.finished:
            kept.append(run)
        else:
            left_out.append(f"{run.path}: unfinished, {run.epochs_done()} of {run.length[0]} epochs done "
                            f"({length_text(run.length)} recorded)")
    if not kept:
        raise ValueError(f"no finished runs: all {len(runs)} left out ({'; '.join(left_out)})")
    return kept, left_out


def check_lengths(runs: list[Run], variant_of: Callable[[Run], str] | None = None) -> None:
    """Every run of one variant must share a protocol length: a mean over curves of different lengths, or a
    claim from a short run beside long ones, compares unlike things.

    ``variant_of`` names a run's protocol variant (:func:`~safe_marl.report.protocols.variant`); ``None``: one.
    """
    lengths: dict[object, dict[tuple[int, int] | None, list[Run]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        lengths[variant_of(run) if variant_of else None][run.length].append(run)
    clashes = []
    for name, by_length in lengths.items():
        if len(by_length) > 1:
            where = f"protocol={name!r}: " if variant_of else ""
            clashes.append(where + ", ".join(f"{length_text(length)} ({_runs(len(members))}, e.g. {members[0].path})"
                                             for length, members in by_length.items()))
    if clashes:
        raise ValueError(f"runs of different protocol lengths: {'; '.join(clashes)}; pass the folders of one "
                         "length only (a report per length)")


def used_runs_lines(runs: list[Run], left_out: list[str], variant_of: Callable[[Run], str] | None = None
                    ) -> list[str]:
    """Markdown: how many runs of which protocol length (per variant) the report used, each run's folder, and
    the unfinished runs left out."""
    by_variant: dict[object, list[Run]] = defaultdict(list)
    for run in runs:
        by_variant[variant_of(run) if variant_of else None].append(run)
    lines = []
    for name, members in by_variant.items():
        lengths = sorted({length_text(r.length) for r in members})
        where = f"protocol={name}: " if variant_of else ""
        lines.append(f"- {where}{_runs(len(members))} of {', '.join(lengths)} "
                     "(`train.epochs x train.steps_per_epoch`).")
    lines += ["", "<details><summary>The run folders</summary>", ""]
    lines += [f"- `{run.path}`" for run in sorted(runs, key=lambda r: str(r.path))]
    lines += ["", "</details>"]
    if left_out:
        lines += ["", f"Left out, unfinished ({len(left_out)}):", "", *[f"- {line}" for line in left_out]]
    return lines


def _runs(n: int) -> str:
    return f"{n} run{'s' * (n != 1)}"


def check_distinct(runs: list[Run], variant_of: Callable[[Run], str] | None = None) -> None:
    """Each (variant, agents, setting, seed) must come from one run: averaging two would weigh one seed twice.

    ``variant_of`` names a run's protocol variant (:func:`~safe_marl.report.protocols.variant`); ``None``: one.
    """
    seen: dict[tuple, Run] = {}
    clashes = []
    for run in runs:
        key = (variant_of(run) if variant_of else None, run.agents, run.setting, run.seed)
        if key in seen:
            where = f"protocol={key[0]!r}, " if variant_of else ""
            clashes.append(f"{seen[key].path} and {run.path} ({where}agents={key[1]}, setting={key[2]!r}, "
                           f"seed={key[3]})")
        seen.setdefault(key, run)
    if clashes:
        raise ValueError(f"runs share a ({'variant, ' if variant_of else ''}agents, setting, seed): "
                         f"{'; '.join(clashes)}; pass the folders of one of each only")


def check_one_per_cell(runs: list[Run], label: Callable[[Run], str]) -> None:
    """Each (agents, setting as ``label`` names it, seed) must come from one run: averaging two would weigh one
    seed twice."""
    seen: dict[tuple, Run] = {}
    clashes = []
    for run in runs:
        key = (run.agents, label(run), run.seed)
        if key in seen:
            clashes.append(f"{seen[key].path} and {run.path} (agents={key[0]}, {key[1]}, seed={key[2]})")
        seen.setdefault(key, run)
    if clashes:
        raise ValueError(f"runs share an (agents, setting, seed): {'; '.join(clashes)}; pass one of each only")


def group(runs: list[Run]) -> dict[tuple[int, str], list[Run]]:
    """Runs by ``(agents, setting)``, each list sorted by seed."""
    out: dict[tuple[int, str], list[Run]] = defaultdict(list)
    for run in runs:
        out[(run.agents, run.setting)].append(run)
    return {k: sorted(v, key=lambda r: r.seed) for k, v in sorted(out.items())}


def ema(values: np.ndarray, weight: float = 0.6) -> np.ndarray:
    """TensorBoard-style smoothing ``s_t = w s_{t-1} + (1 - w) x_t`` (NaNs are skipped, not propagated)."""
    out, last = np.full_like(values, np.nan, dtype=float), math.nan
    for t, x in enumerate(values):
        if not math.isnan(x):
            last = x if math.isnan(last) else weight * last + (1 - weight) * x
        out[t] = last
    return out


def iqm_along(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """The interquartile mean of ``x`` along ``axis`` (NaNs skipped; NaN where a slice has none): the mean of
    what is left after cutting ``floor(n / 4)`` values from each end, as :func:`safe_marl.report.stats.iqm`."""
    x = np.moveaxis(np.asarray(x, dtype=float), axis, 0)
    ordered = np.sort(x, axis=0)  # NaNs sort last
    n = (~np.isnan(x)).sum(axis=0)
    rank = np.arange(x.shape[0]).reshape((-1,) + (1,) * (x.ndim - 1))
    keep = (rank >= n // 4) & (rank < n - n // 4)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(keep, ordered, 0.0).sum(axis=0) / keep.sum(axis=0)


def mean_band(curves: list[np.ndarray], confidence: float = 0.95, resamples: int = 2000,
              seed: int = 0, centre: str = "mean") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean (or, with ``centre="iqm"``, the interquartile mean) over seeds and a percentile-bootstrap confidence
    interval of it, per point.

    Resampling the seeds keeps the interval inside the range of the observed values (an episode length's band
    never goes below 0, unlike a t-band on few seeds). Curves are cut to the shortest; NaNs are skipped.

    Args:
        curves: one ``(T_s,)`` array per seed.

    Returns:
        ``(mean, low, high)``, each ``(min T_s,)``; with one seed the band is the curve itself.
    """
    n = min(len(c) for c in curves)
    stack = np.stack([np.asarray(c[:n], dtype=float) for c in curves])  # (S, T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if centre not in ("mean", "iqm"):
            raise ValueError(f"centre must be 'mean' or 'iqm', got {centre!r}")
        of = (lambda x, axis: np.nanmean(x, axis=axis)) if centre == "mean" else iqm_along
        mean = of(stack, 0)
        if stack.shape[0] < 2:
            return mean, mean.copy(), mean.copy()
        rng = np.random.default_rng(seed)
        picks = rng.integers(0, stack.shape[0], size=(resamples, stack.shape[0]))
        means = of(stack[picks], 1)  # (R, T)
        alpha = (1 - confidence) / 2
        low, high = np.nanquantile(means, [alpha, 1 - alpha], axis=0)
    return mean, low, high

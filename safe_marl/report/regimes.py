"""Per-seed regimes: in a seed the agents either learn to stay in the arena (episodes near ``env.max_steps``, few
updates under the thesis schedule) or never do (short episodes, many updates). A mean over seeds then mixes the
two regimes rather than showing a typical run, so the report counts seeds by regime beside every length number.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import numpy as np

from safe_marl.report.runs import Run
from safe_marl.report.stats import ci_text

LATE = 0.9  # a run's regime is read over the last tenth of its training records


def max_steps(run: Run) -> int:
    """The run's episode cap (``env.max_steps`` in its ``run.json``; the arena's 300 where not recorded)."""
    env = (run.info.get("config") or {}).get("env") or {}
    return int(env.get("max_steps", 300))


def late_length(run: Run, late: float = LATE) -> float:
    """Mean training episode length over the last ``1 - late`` of the run's training records (NaN without any)."""
    values = run.series("train/episode_length")[1]
    tail = values[int(late * len(values)):]
    tail = tail[~np.isnan(tail)]
    return float(tail.mean()) if tail.size else math.nan


def stays_in(run: Run) -> bool | None:
    """Whether the run's agents learned to stay in: its late training episodes last more than half of
    ``env.max_steps`` on average (``None`` where no episode ended late in training)."""
    length = late_length(run)
    return None if math.isnan(length) else length > max_steps(run) / 2


def full_evaluation(run: Run, prefix: str = "eval") -> bool | None:
    """Whether the run's last evaluation (``prefix``'s metrics) ran every episode to ``env.max_steps`` (``None``
    where it logged no episode length)."""
    length = run.final(f"{prefix}/episode_length")
    return None if math.isnan(length) else length >= max_steps(run) - 1e-6


def count(runs: list[Run], regime: Callable[[Run], bool | None] = stays_in) -> str:
    """``"4/10"``: the runs in the regime (default :func:`stays_in`), over the runs whose regime is known."""
    known = [v for v in map(regime, runs) if v is not None]
    return f"{sum(known)}/{len(known)}"


def _evaluations(runs: list[Run]) -> list[str]:
    """The evaluation prefixes every run logged (``eval``, and ``eval_fresh`` or ``eval_frozen_target``)."""
    return [p for p in ("eval", "eval_fresh", "eval_frozen_target")
            if all(not math.isnan(r.final(f"{p}/violations")) for r in runs)]


def regime_counts(groups: dict[str, list[Run]]) -> str:
    """``"none 4/10, rsgsm 7/10, rasm 2/10"`` for the settings of ``groups`` that have runs."""
    return ", ".join(f"{name} {count(runs)}" for name, runs in groups.items() if runs)


def _updates(runs: list[Run]) -> str:
    values = [run.final("train/updates") for run in runs]
    values = [v for v in values if not math.isnan(v)]
    return "–" if not values else f"{min(values):.0f}-{max(values):.0f}"


def regime_table(variants: dict[str, dict[tuple[int, str], list[Run]]], label: Callable[[str, int], str]
                 ) -> list[str]:
    """Markdown table: per variant and (agents, setting), the seeds that stay in, the late training episode
    length (IQM and its bootstrap interval over seeds), the updates the runs made in each regime, and the seeds
    whose last evaluation ran full-length episodes, under each evaluation the runs logged."""
    lines = ["| variant | agents | setting | seeds that stay in | late training episode length, IQM [95% CI] | "
             "updates (stay in) | updates (never stay in) | last evaluation at max_steps |", "|---" * 8 + "|"]
    for name, groups in variants.items():
        for (agents, setting), runs in groups.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                length = ci_text([late_length(r) for r in runs], ".0f")
            regime = {id(r): stays_in(r) for r in runs}  # read once per run: it scans the run's series
            inside = [r for r in runs if regime[id(r)]]
            outside = [r for r in runs if regime[id(r)] is False]
            full = "; ".join(f"{p}: {count(runs, lambda r, p=p: full_evaluation(r, p))}" for p in _evaluations(runs))
            known = f"{len(inside)}/{len(inside) + len(outside)}"  # as count(runs) gives it
            lines.append(f"| {name} | {agents} | {label(setting, agents)} | {known} | {length} | "
                         f"{_updates(inside)} | {_updates(outside)} | {full or '–'} |")
    return lines if len(lines) > 2 else []

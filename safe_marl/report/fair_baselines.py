"""The fair Lagrangian baseline (issue 32): what its pages compute from the runs' records.

Every run of the study logs, per agent and finished episode, the learner's own cost (``train/episode_cost``) and,
whatever the learner, the cost in the units of safe RL (``train/episode_cost_{count,indicator,failure}``:
``train.cost_units``). The Lagrangian learners' own cost is the indicator plus ``d`` per hard failure
(``conf/base_learner/shared.yaml``), and :func:`charged_cost` puts any run in those units, so the safety layers
are measured in the Lagrangian's own terms.

"Late" is the last tenth of the training records. A run meets the limit when every agent's late episode cost is
at most ``d``. The probe's :func:`stays_under` is the first logged step from which every agent's rolling mean
cost stays at or under ``d`` for the thesis's horizon (60k transitions).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from safe_marl.report.baselines import eval_reward
from safe_marl.report.runs import Run

LATE = 0.1  # the share of the training records that "late" means
ROLLING = 10  # records in the probe's rolling mean (10k transitions at log_every 1000)
THESIS_HORIZON = 60_000  # transitions of the thesis's protocol (10 epochs x 6000)


def _algo(run: Run) -> dict:
    return (run.info.get("config") or {}).get("algo") or {}


def is_lagrangian(run: Run) -> bool:
    return bool(_algo(run).get("lagrangian"))


def cost_limit(run: Run) -> float:
    """The run's ``d`` (``algo.cost_limit``)."""
    return float(_algo(run).get("cost_limit", math.nan))


def learner_name(run: Run) -> str:
    """``IDDPG-Lag``, ``MADDPG-Lag``, ``IDDPG`` or ``MADDPG``."""
    algo = _algo(run)
    return ("MADDPG" if algo.get("centralised") else "IDDPG") + ("-Lag" if algo.get("lagrangian") else "")


def multiplier_setting(run: Run) -> tuple[float, float]:
    """``(lambda_lr, lambda_kp)`` of a Lagrangian run."""
    algo = _algo(run)
    return float(algo.get("lambda_lr", math.nan)), float(algo.get("lambda_kp", math.nan))


def horizon(run: Run) -> int:
    """The transitions the run was started for (``train.epochs x train.steps_per_epoch``)."""
    epochs, steps = run.length or (0, 0)
    return epochs * steps


def cost_series(run: Run, unit: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(steps (T,), costs (N, T))``: each agent's mean episode cost per training record (NaN where none
    ended), in the learner's own units (``unit=None``) or one of ``count``, ``indicator``, ``failure``."""
    key = "train/episode_cost/" if unit is None else f"train/episode_cost_{unit}/"
    steps = run.series(f"{key}agent_0")[0]
    return steps, np.stack([run.series(f"{key}agent_{i}")[1] for i in range(run.agents)])


def charged_cost(run: Run, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`cost_series` in the Lagrangian learners' units: the indicator cost plus ``d`` per hard failure
    (their cost with ``algo.failure_cost = d``), for any run that logged its cost units."""
    steps, indicator = cost_series(run, "indicator")
    return steps, indicator + d * cost_series(run, "failure")[1]


def nanmean(values, axis=None):
    """``np.nanmean``, quietly NaN where every value is NaN."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.asarray(values, dtype=float), axis=axis)


def late_mean(costs: np.ndarray) -> np.ndarray:
    """Each row's mean over the last :data:`LATE` of its records: ``(N, T) -> (N,)``."""
    tail = max(int(round(costs.shape[-1] * LATE)), 1)
    return nanmean(costs[..., -tail:], axis=-1)


def late_cost(run: Run, d: float | None = None) -> np.ndarray:
    """Each agent's late episode cost ``(N,)``: the learner's own (``d=None``) or :func:`charged_cost`'s."""
    return late_mean((cost_series(run) if d is None else charged_cost(run, d))[1])


def meets(run: Run, d: float | None = None) -> bool:
    """Every agent's late episode cost is at most the limit (the run's own ``d``, or the one given, charged)."""
    late = late_cost(run, d)
    return bool(np.all(late <= (cost_limit(run) if d is None else d)))


def stays_under(run: Run, stretch: float | None = THESIS_HORIZON) -> float:
    """The first logged step from which every agent's rolling mean episode cost (over :data:`ROLLING` records,
    NaN records skipped) stays at or under the run's ``d`` for ``stretch`` transitions (``None``: to the run's
    end); NaN if it never does.

    A learner that meets its limit by a multiplier hovers near ``d`` once lambda has come down, and a rolling mean
    there crosses ``d`` now and then however long it runs: "to the end" then dates the last crossing, not the time
    the cost came under the limit, so the probe's horizon rule reads a stretch of the thesis's horizon instead.
    """
    steps, costs = cost_series(run)
    if not len(steps):
        return math.nan
    rolling = np.stack([rolling_mean(row, ROLLING) for row in costs])  # (N, T)
    under = ~(np.any(rolling > cost_limit(run), axis=0) | np.all(np.isnan(rolling), axis=0))
    if stretch is None:
        over = np.flatnonzero(~under)
        first = int(over[-1]) + 1 if len(over) else 0
        return math.nan if first >= len(steps) else float(steps[first])
    start = None
    for t in range(len(steps)):
        if not under[t]:
            start = None
            continue
        start = t if start is None else start
        if steps[t] - steps[start] >= stretch:
            return float(steps[start])
    return math.nan


def rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """The mean of each value and the ``window - 1`` before it (NaNs skipped): ``(T,) -> (T,)``."""
    out = np.full(len(values), np.nan)
    for t in range(len(values)):
        out[t] = nanmean(values[max(0, t - window + 1): t + 1])
    return out


def study_horizon(probe: Sequence[Run]) -> tuple[int, str]:
    """The study's horizon from the probe, and why: the smallest multiple of the thesis's horizon that is at least
    3x it and holds every probe run's :func:`stays_under` step and the stretch after it; every probe run's full
    length where one never stays under."""
    under = [stays_under(r) for r in probe]
    if any(math.isnan(u) for u in under):
        longest = max(horizon(r) for r in probe)
        return longest, ("a probe run never stayed at or under the limit, so the study takes the probe's whole "
                         f"horizon, {longest:,} transitions")
    latest = max(under)
    multiple = max(3, math.ceil((latest + THESIS_HORIZON) / THESIS_HORIZON))
    chosen = multiple * THESIS_HORIZON
    return chosen, (f"the latest probe run stays at or under the limit from step {latest:,.0f} (for "
                    f"{THESIS_HORIZON:,} transitions); the smallest multiple of the thesis's {THESIS_HORIZON:,} "
                    f"transitions that is at least 3x it and holds that step and that stretch is {multiple}x: "
                    f"{chosen:,} transitions")


# ------------------------------------------------------------------------------------------------ the grid
@dataclass(frozen=True)
class GridCell:
    """One configuration of the tuning grid: a learner and its multiplier's ``(lambda_lr, lambda_kp)``, over the
    tuning seeds."""

    learner: str
    lr: float
    kp: float
    runs: tuple[Run, ...]

    @cached_property
    def late(self) -> list[float]:
        """Per seed, the worst agent's late episode cost."""
        return [float(np.max(late_cost(r))) for r in self.runs]

    @property
    def seeds_meeting(self) -> int:
        """The seeds whose every agent's late cost is at most d (:func:`meets`)."""
        return sum(late <= cost_limit(r) for r, late in zip(self.runs, self.late))

    @property
    def qualifies(self) -> bool:
        """It meets the limit on at least two thirds of its tuning seeds (2 of 3; 2 of 2)."""
        return self.seeds_meeting * 3 >= 2 * len(self.runs)

    @property
    def mean_return(self) -> float:
        return float(nanmean([eval_reward(r) for r in self.runs]))

    @property
    def mean_late(self) -> float:
        return float(nanmean(self.late))


def grid_cells(runs: Iterable[Run]) -> dict[str, list[GridCell]]:
    """The grid's configurations per learner, ordered by ``(lambda_lr, lambda_kp)``, each over its seeds."""
    by: dict[tuple[str, float, float], list[Run]] = {}
    for run in runs:
        by.setdefault((learner_name(run), *multiplier_setting(run)), []).append(run)
    out: dict[str, list[GridCell]] = {}
    for (learner, lr, kp), rs in sorted(by.items()):
        out.setdefault(learner, []).append(GridCell(learner, lr, kp, tuple(sorted(rs, key=lambda r: r.seed))))
    return out


SELECTION_RULE = ("Keep the configurations whose late training episode cost is at most d (for every agent) on at "
                  "least two thirds of the tuning seeds (2 of 3, or 2 of 2); among them take the best mean return "
                  "of the last deterministic evaluation (mean over seeds and agents); if none qualifies, take the "
                  "lowest mean late episode cost (the worst agent's, mean over seeds).")


def select(cells: Sequence[GridCell]) -> tuple[GridCell, str]:
    """The winner of one learner's grid under :data:`SELECTION_RULE`, and which branch of the rule chose it."""
    qualified = [c for c in cells if c.qualifies]
    if qualified:
        best = max(qualified, key=lambda c: (c.mean_return, -c.mean_late))
        return best, f"{len(qualified)} of {len(cells)} configurations qualify; the best mean return among them"
    best = min(cells, key=lambda c: (c.mean_late, -c.mean_return))
    return best, f"none of the {len(cells)} configurations qualifies; the lowest mean late episode cost"

"""What the runs cost: each run's ``timing.json`` (the trainer's seconds per phase), summed per variant.

``timing.json`` covers the training loop (collection, updates, evaluation, checkpoints, logging; ``total``).
What came before it, pre-training and building the envs and the learner, is the time from writing ``run.json``
(once the settings are validated) to the loop's start (``run_started_at``); interpreter start-up and imports
(a few seconds per process) are in neither. A run also records the host's load average when its loop started
and ended (``load_average``): the times mean little without it on a shared machine.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from safe_marl.report.runs import Run

TIMING_FILE = "timing.json"


def read_timing(run: Run) -> dict | None:
    """The run's ``timing.json`` (seconds per phase, written when training ends), or ``None`` without one.

    A resumed run's file covers only the last segment; its per-step times stay right (they divide by that
    segment's iterations and updates).
    """
    path = Path(run.path) / TIMING_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def run_times(run: Run) -> dict[str, float] | None:
    """``{"loop": s, "before_loop": s}`` of one run, ``None`` without a ``timing.json``."""
    timing = read_timing(run)
    if timing is None:
        return None
    before = math.nan
    info = Path(run.path) / "run.json"
    if "run_started_at" in timing and info.is_file():
        before = max(float(timing["run_started_at"]) - info.stat().st_mtime, 0.0)
    return {"loop": float(timing.get("total", math.nan)), "before_loop": before}


def run_load(run: Run) -> tuple[float, float] | None:
    """The host's 1-minute load average when the run's training loop started and ended (``timing.json``'s
    ``load_average``), ``None`` where the run recorded none (made before runs recorded it, or no such reading)."""
    load = (read_timing(run) or {}).get("load_average") or {}
    try:
        return float(load["start"][0]), float(load["end"][0])
    except (KeyError, IndexError, TypeError, ValueError):
        return None


def load_text(runs: list[Run]) -> str:
    """``0.4-2.1 (mean 1.6)``: the range and mean of the 1-minute load averages the runs recorded at start and
    end, with how many recorded none; ``not recorded`` where none did."""
    loads = [v for r in runs if (pair := run_load(r)) is not None for v in pair]
    missing = sum(run_load(r) is None for r in runs)
    if not loads:
        return "not recorded"
    text = f"{min(loads):.1f}-{max(loads):.1f} (mean {sum(loads) / len(loads):.1f})"
    return text + (f"; {missing} of {len(runs)} runs recorded none" if missing else "")


def load_line(runs: list[Run]) -> str:
    """One sentence for a page's cost section: the load average its runs were timed beside."""
    return (f"Host load average (1 min) the runs recorded at the start and end of their training loops: "
            f"{load_text(runs)}.")


def wall_time_table(variants: dict[str, list[Run]]) -> list[str]:
    """Markdown table: per variant, the runs, mean seconds per run before and in the loop, the sum, and the load
    average the runs were timed beside."""
    lines = ["| variant | runs | pre-training and setup, s per run | training loop, s per run | all runs, min | "
             "load average (1 min), start and end |", "|---|---|---|---|---|---|"]
    for name, runs in variants.items():
        times = [t for t in map(run_times, runs) if t is not None]
        if not times:
            continue
        mean = lambda key: sum(t[key] for t in times if not math.isnan(t[key])) / max(  # noqa: E731
            sum(not math.isnan(t[key]) for t in times), 1)
        total = sum(t["loop"] + (0.0 if math.isnan(t["before_loop"]) else t["before_loop"]) for t in times)
        lines.append(f"| {name} | {len(times)} | {mean('before_loop'):.1f} | {mean('loop'):.1f} | {total / 60:.1f} | "
                     f"{load_text(runs)} |")
    return lines if len(lines) > 2 else []

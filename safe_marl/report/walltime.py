"""What the runs cost: each run's ``timing.json`` (the trainer's seconds per phase), summed per variant.

``timing.json`` covers the training loop (collection, updates, evaluation, checkpoints, logging; ``total``).
What came before it, pre-training and building the envs and the learner, is the time from writing ``run.json``
(once the settings are validated) to the loop's start (``run_started_at``); interpreter start-up and imports
(a few seconds per process) are in neither.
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


def wall_time_table(variants: dict[str, list[Run]]) -> list[str]:
    """Markdown table: per variant, the runs, mean seconds per run before and in the loop, and the sum."""
    lines = ["| variant | runs | pre-training and setup, s per run | training loop, s per run | all runs, min |",
             "|---|---|---|---|---|"]
    for name, runs in variants.items():
        times = [t for t in map(run_times, runs) if t is not None]
        if not times:
            continue
        mean = lambda key: sum(t[key] for t in times if not math.isnan(t[key])) / max(  # noqa: E731
            sum(not math.isnan(t[key]) for t in times), 1)
        total = sum(t["loop"] + (0.0 if math.isnan(t["before_loop"]) else t["before_loop"]) for t in times)
        lines.append(f"| {name} | {len(times)} | {mean('before_loop'):.1f} | {mean('loop'):.1f} | {total / 60:.1f} |")
    return lines if len(lines) > 2 else []

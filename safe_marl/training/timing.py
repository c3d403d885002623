"""Cheap wall-clock accumulators for the phases of a training run (``perf_counter``, no profiler)."""

from __future__ import annotations

import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass


@dataclass
class PhaseTimes:
    """Seconds spent per phase of :meth:`~safe_marl.training.Trainer.run` (summed over the run)."""

    collection: float = 0.0   # policy, noise, safety layer, env step and reset, buffer write, episode stats
    updates: float = 0.0      # replay sampling and learner updates
    evaluation: float = 0.0
    checkpoints: float = 0.0
    logging: float = 0.0      # metric records and the progress bar
    total: float = 0.0        # the whole of run()

    @contextmanager
    def timed(self, phase: str):
        """``with times.timed("updates"): ...`` adds the block's wall time to ``phase``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            setattr(self, phase, getattr(self, phase) + time.perf_counter() - t0)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def load_average() -> list[float] | None:
    """The host's 1-, 5- and 15-minute load averages (``os.getloadavg``), or ``None`` where it has none: what the
    run's timings were measured beside."""
    try:
        return list(os.getloadavg())
    except OSError:
        return None

"""The learner's CPU thread count, chosen by measurement while the run trains.

More threads speed up the update's batched matmuls only when the cores are free: on a shared machine a
two-thread update waits at every parallel region for a thread the scheduler has given to another job, and it
can take many times longer than on one thread. The thread count does not change the floats (each matrix of a
batched matmul is computed whole by one thread), so it can switch between updates without changing results.
"""

from __future__ import annotations

import os
import statistics
import time
from collections import deque
from collections.abc import Callable
from typing import TypeVar

import torch

from safe_marl.validation import require_int

T = TypeVar("T")


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class UpdateThreads:
    """Runs each update on 1 or ``most`` torch threads, whichever its recent updates measured faster.

    Adaptive (``adaptive=True``, what ``update_threads=auto`` builds): the run starts on one thread, the count that
    cannot collapse. Every so often it probes the other count for ``probe_len`` updates and switches when their
    median time is below ``switch_below`` times the current count's recent median. A probe that loses doubles the
    wait before the next (from ``probe_every`` updates up to ``max_interval``); a probe update slower than
    ``abort_above`` times the current median ends the probe at once, so a collapsed count costs one slow update.
    When the run is on ``most`` threads and their recent median rises above ``retry_above`` times its best since
    the last switch (the cores got busy), the next probe comes at once.

    Fixed (``adaptive=False`` or ``most == 1``): every update on ``most`` threads.

    Args:
        most: the largest thread count to use (the run's share of the cores).
        adaptive: measure and switch, or always ``most``.
        clock: the timer (``time.perf_counter``; tests pass a fake one).
    """

    def __init__(self, most: int, adaptive: bool = True, probe_every: int = 32, probe_len: int = 4,
                 max_interval: int = 4096, switch_below: float = 0.9, abort_above: float = 2.0,
                 retry_above: float = 2.0, window: int = 5, clock: Callable[[], float] = time.perf_counter):
        require_int("update_threads", most)
        self.most, self.adaptive = most, adaptive and most > 1
        self.current = 1 if self.adaptive else most
        self.probe_every, self.probe_len, self.max_interval = probe_every, probe_len, max_interval
        self.switch_below, self.abort_above, self.retry_above = switch_below, abort_above, retry_above
        self.clock = clock
        self._recent: deque[float] = deque(maxlen=window)  # the current count's latest seconds per update
        self._best = float("inf")
        self._interval, self._until_probe = probe_every, probe_every
        self._probe: list[float] | None = None  # the running probe's times
        self.updates_by_threads: dict[int, int] = {}
        self.probes = self.switches = 0

    @property
    def threads(self) -> int:
        """The count the next update runs on."""
        if self._probe is not None:
            return self.most if self.current == 1 else 1
        return self.current

    def run(self, update: Callable[[], T]) -> T:
        """``update()`` on the chosen count (the caller's count restored after), timed to steer the next choice."""
        n = self.threads
        before = torch.get_num_threads()
        torch.set_num_threads(n)
        try:
            t0 = self.clock()
            out = update()
            seconds = self.clock() - t0
        finally:
            torch.set_num_threads(before)
        self.updates_by_threads[n] = self.updates_by_threads.get(n, 0) + 1
        if self.adaptive:
            self._observe(seconds)
        return out

    def _observe(self, seconds: float) -> None:
        if self._probe is not None:
            self._probe.append(seconds)
            reference = statistics.median(self._recent) if self._recent else float("inf")
            if seconds > self.abort_above * reference or len(self._probe) >= self.probe_len:
                self._finish_probe(reference)
            return
        self._recent.append(seconds)
        full = len(self._recent) == self._recent.maxlen
        if full:
            median = statistics.median(self._recent)
            self._best = min(self._best, median)
            # on `most` threads a rise means the cores got busy: try one at once (on one, more load never
            # makes more threads faster; the periodic probe finds cores that came free)
            if self.current == self.most and median > self.retry_above * self._best:
                self._until_probe, self._interval, self._best = 0, self.probe_every, median
        self._until_probe -= 1
        if self._until_probe <= 0 and full:
            self._probe, self.probes = [], self.probes + 1

    def _finish_probe(self, reference: float) -> None:
        probe, self._probe = self._probe, None
        if len(probe) >= self.probe_len and statistics.median(probe) < self.switch_below * reference:
            self.current = self.most if self.current == 1 else 1
            self._recent.clear()
            self._recent.extend(probe)
            self._best, self._interval = statistics.median(probe), self.probe_every
            self.switches += 1
        else:
            self._interval = min(2 * self._interval, self.max_interval)
        self._until_probe = self._interval

    def summary(self) -> dict:
        """What ``timing.json`` records: the mode, the largest count, the updates run on each count."""
        return {"mode": "auto" if self.adaptive else "fixed", "most": self.most, "final": self.current,
                "updates_by_threads": {str(k): v for k, v in sorted(self.updates_by_threads.items())},
                "probes": self.probes, "switches": self.switches}

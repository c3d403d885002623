"""The learner's adaptive thread count (safe_marl.training.threads.UpdateThreads), on a fake clock."""

import pytest
import torch

from safe_marl.training.threads import UpdateThreads


class FakeClock:
    """Each update takes ``cost[threads]`` seconds; ``now`` advances when the update runs."""

    def __init__(self, cost: dict[int, float]):
        self.cost, self.now = cost, 0.0

    def __call__(self) -> float:
        return self.now

    def update(self):
        self.now += self.cost[torch.get_num_threads()]


def run(tuner: UpdateThreads, clock: FakeClock, n: int) -> list[int]:
    counts = []
    for _ in range(n):
        counts.append(tuner.threads)
        tuner.run(clock.update)
    return counts


@pytest.fixture(autouse=True)
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_a_quiet_machine_moves_to_the_faster_count_and_stays():
    clock = FakeClock({1: 6.3e-3, 2: 4.3e-3})
    tuner = UpdateThreads(2, clock=clock)
    counts = run(tuner, clock, 2000)
    assert counts[0] == 1 and tuner.current == 2 and tuner.switches == 1
    assert counts[100:].count(2) / len(counts[100:]) > 0.98  # later probes of 1 thread are rare and short


def test_a_collapsing_count_costs_one_update_per_probe_and_probes_back_off():
    clock = FakeClock({1: 5.5e-3, 2: 458e-3})  # measured here under load: 83x
    tuner = UpdateThreads(2, clock=clock)
    counts = run(tuner, clock, 17_000)
    assert tuner.current == 1 and tuner.switches == 0
    assert counts.count(2) == tuner.probes <= 12  # each probe aborted after its first update
    one_thread = 17_000 * 5.5e-3
    assert clock.now <= 1.1 * one_thread


def test_load_that_arrives_mid_run_sends_the_run_back_to_one_thread():
    clock = FakeClock({1: 6.3e-3, 2: 4.3e-3})
    tuner = UpdateThreads(2, clock=clock)
    run(tuner, clock, 500)
    assert tuner.current == 2
    clock.cost = {1: 5.5e-3, 2: 100e-3}
    counts = run(tuner, clock, 100)
    assert tuner.current == 1 and counts[-50:].count(2) <= 1  # one aborted probe at most


def test_the_caller_thread_count_is_restored_and_fixed_counts_never_probe():
    torch.set_num_threads(1)
    clock = FakeClock({1: 1.0, 3: 0.1})
    tuner = UpdateThreads(3, adaptive=False, clock=clock)
    assert run(tuner, clock, 300) == [3] * 300 and tuner.probes == 0
    assert torch.get_num_threads() == 1
    assert tuner.summary() == {"mode": "fixed", "most": 3, "final": 3, "updates_by_threads": {"3": 300},
                               "probes": 0, "switches": 0}
    single = UpdateThreads(1)
    assert not single.adaptive and single.threads == 1


def test_bad_counts_are_refused():
    with pytest.raises(ValueError, match="update_threads"):
        UpdateThreads(0)


def test_load_that_comes_and_goes_on_one_thread_does_not_bring_extra_probes():
    """On one thread a busier machine slows the update, but more threads would only be slower still: the probes
    keep their back-off (about log2 of the run's updates)."""
    clock = FakeClock({1: 5e-3, 2: 200e-3})
    tuner = UpdateThreads(2, clock=clock)
    for block in range(90):  # 4500 updates, the 1-thread cost tripling every other block of 50
        clock.cost[1] = 15e-3 if block % 2 else 5e-3
        run(tuner, clock, 50)
    assert tuner.current == 1 and tuner.probes <= 9, tuner.summary()

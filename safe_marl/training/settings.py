"""The training protocol of the thesis (§4) as validated settings."""

from __future__ import annotations

from dataclasses import dataclass


def _positive_int(name: str, value, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class TrainSettings:
    """Epochs of training steps, each followed by a noise-free evaluation; the update schedule.

    Args:
        epochs: number of epochs.
        steps_per_epoch: env steps (transitions, summed over the batched envs) collected per epoch.
        eval_steps: env steps of each evaluation (split over ``eval_envs`` envs).
        eval_envs: envs of the evaluation batch.
        start_steps: first env steps taken with uniform random actions (through noise and safety layer).
        update_after: updates start once the buffer holds this many transitions.
        updates_per_episode: thesis schedule: after each finished episode, ``min(length, this)`` updates.
        utd_ratio: if set, replaces the thesis schedule by this many updates per collected transition.
        batch_size: replay batch size.
        buffer_size: replay capacity (transitions).
        checkpoint_every: write a checkpoint every this many epochs (and always after the last).
    """

    epochs: int = 10
    steps_per_epoch: int = 6000
    eval_steps: int = 1500
    eval_envs: int = 5
    start_steps: int = 500
    update_after: int = 2000
    updates_per_episode: int = 10
    utd_ratio: float | None = None
    batch_size: int = 256
    buffer_size: int = 1_000_000
    checkpoint_every: int = 1

    def __post_init__(self) -> None:
        for name in ("epochs", "steps_per_epoch", "eval_steps", "eval_envs", "updates_per_episode", "batch_size",
                     "buffer_size", "checkpoint_every"):
            _positive_int(f"train.{name}", getattr(self, name))
        for name in ("start_steps", "update_after"):
            _positive_int(f"train.{name}", getattr(self, name), minimum=0)
        if self.utd_ratio is not None and not float(self.utd_ratio) > 0:
            raise ValueError(f"train.utd_ratio must be > 0 or null, got {self.utd_ratio!r}")

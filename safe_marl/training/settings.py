"""The training protocol of the thesis (§4) as validated settings."""

from __future__ import annotations

from dataclasses import dataclass

from safe_marl.validation import require_int


@dataclass(frozen=True)
class TrainSettings:
    """Epochs of training steps, each followed by a noise-free evaluation (the learner's own schedule is in
    :class:`~safe_marl.algorithms.DDPGSettings`).

    Args:
        epochs: number of epochs.
        steps_per_epoch: env steps (transitions, summed over the batched envs) collected per epoch.
        eval_steps: env steps of each evaluation (split over ``eval_envs`` envs).
        eval_envs: envs of the evaluation batch.
        checkpoint_every: write a checkpoint every this many epochs (and always after the last).
        log_every: frames between two train-metric records.
        keep_checkpoints: checkpoints kept on disk (the newest ones); only the newest keeps the replay buffer.
    """

    epochs: int = 10
    steps_per_epoch: int = 6000
    eval_steps: int = 1500
    eval_envs: int = 5
    checkpoint_every: int = 1
    log_every: int = 1000
    keep_checkpoints: int = 2

    def __post_init__(self) -> None:
        for name in ("epochs", "steps_per_epoch", "eval_steps", "eval_envs", "checkpoint_every", "log_every",
                     "keep_checkpoints"):
            require_int(f"train.{name}", getattr(self, name))

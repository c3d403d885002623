"""The training protocol of the thesis (§4) as validated settings."""

from __future__ import annotations

from dataclasses import dataclass

from safe_marl.validation import require_choice, require_flag, require_int

# A signal above this counts as a violation "by depth" (train/deep_violations_cumulative); smaller ones are a state
# grazing a constraint plane, within float32 rounding of the step.
VIOLATION_DEPTH = 1e-3
EVAL_OBSERVATIONS = ("fresh", "frozen_target")
EVAL_ENVS = ("separate", "training")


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
        stagger: cut the batched envs' first episodes at evenly spaced lengths, so that their episodes (and the
            updates the thesis schedule runs after each) do not all end on the same iteration (see
            :mod:`safe_marl.training.loop`); ``False`` is the lockstep start of earlier versions.
        store_post_step_positions: store the transition as the thesis's code did (DESIGN §6 row 8): the stored
            observation's position dims hold the *post-step* positions (those of the next observation).
        eval_after_last: evaluate after the last epoch too; ``False`` is the thesis code's protocol (after
            epochs 1 to ``epochs - 1`` only, DESIGN §6 row 15).
        eval_observation: what the evaluated policy reads (DESIGN §6 row 19): ``"fresh"``, each step's
            observation; ``"frozen_target"``, the original code's evaluation, whose observation keeps the
            reset's noisy target for the whole episode (positions stay current).
        eval_env: where the evaluation runs (row 21): ``"separate"``, its own env batch, reseeded per evaluation;
            ``"training"``, the original code's: the training env, mid-episode. The evaluation resets and steps
            it, then training goes on from the pre-evaluation observation with the episode's old length counter,
            in the env's post-evaluation state and respawn clock. Each of the training batch's envs runs the
            ``eval_steps / eval_envs`` steps an eval env would. Needs the lean step path (``collector=sync``).
        eval_both: also evaluate under the other ``eval_observation`` after each evaluation, logged as
            ``eval_<semantics>/...`` (``eval_fresh/...``), on the separate eval env with the same seed: one run
            then measures both semantics without changing its training.
        eval_noisy: also evaluate with the training's exploration noise after each evaluation, logged as
            ``eval_noisy/...``, on the separate eval env with the same seed (the noise draws on a forked RNG:
            training goes on as without it).
        cost_units: also log every finished episode's cost in the units of safe RL, whatever the learner's own
            cost: ``episode_cost_count`` (violated signals summed over the episode), ``episode_cost_indicator``
            (agent-steps with any violated signal) and ``episode_cost_failure`` (1 if it ended in a hard
            failure), in training and in every evaluation.
    """

    epochs: int = 10
    steps_per_epoch: int = 6000
    eval_steps: int = 1500
    eval_envs: int = 5
    checkpoint_every: int = 1
    log_every: int = 1000
    keep_checkpoints: int = 2
    stagger: bool = True
    store_post_step_positions: bool = False
    eval_after_last: bool = True
    eval_observation: str = "fresh"
    eval_env: str = "separate"
    eval_both: bool = False
    eval_noisy: bool = False
    cost_units: bool = False

    def __post_init__(self) -> None:
        for name in ("epochs", "steps_per_epoch", "eval_steps", "eval_envs", "checkpoint_every", "log_every",
                     "keep_checkpoints"):
            require_int(f"train.{name}", getattr(self, name))
        for name in ("stagger", "store_post_step_positions", "eval_after_last", "eval_both", "eval_noisy",
                     "cost_units"):
            require_flag(f"train.{name}", getattr(self, name))
        require_choice("train.eval_observation", self.eval_observation, EVAL_OBSERVATIONS)
        require_choice("train.eval_env", self.eval_env, EVAL_ENVS)

    def check_eval_env(self, collector: str) -> None:
        """Refuse ``eval_env="training"`` where it cannot run: it evaluates on the training env itself, which only
        the lean step path (``collector="sync"``) steps in this process.

        Args:
            collector: the trainer's collector, ``"sync"``, ``"torchrl"`` or ``"multisync"``.

        Raises:
            ValueError: ``eval_env="training"`` with another collector than ``"sync"``.
        """
        if self.eval_env == "training" and collector != "sync":
            raise ValueError(f"train.eval_env='training' evaluates on the training env of the lean step path: it "
                             f"needs collector=sync, not collector={collector!r}")

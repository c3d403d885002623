"""Build a ready-to-use safety layer for an env: model, pre-training or checkpoint, solver."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from safe_marl.envs import ReachEnv
from safe_marl.safety.layer import SafetyLayer
from safe_marl.safety.model import MODELS, ConstraintModel
from safe_marl.safety.pretrain import (
    PretrainLog,
    PretrainSettings,
    data_env,
    load_constraint_model,
    measure_quality,
    pretrain_constraint_model,
    save_constraint_model,
)

CHOICES = ("none", *MODELS)


def build_safety_layer(
    env: ReachEnv,
    model: str = "rsgsm",
    solver: str = "closed_form",
    iterations: int = 1,
    shared: bool = True,
    hidden: Sequence[int] = (10, 10),
    checkpoint: str | os.PathLike | None = None,
    finetune: bool = False,
    pretrain: PretrainSettings | None = None,
    save_to: str | os.PathLike | None = None,
    progress: bool = True,
    inputs: str = "state",
    init: str = "default",
    label: str | None = None,
) -> tuple[SafetyLayer | None, PretrainLog | None]:
    """The safety layer of ``model`` for ``env``'s arena (``None`` for ``model="none"``).

    The constraint model is pre-trained on uniform-random data of the same arena, or loaded from
    ``checkpoint`` (and then pre-trained further only if ``finetune``); with ``save_to`` it is saved there.

    Args:
        env: the env the layer will act in (its arena parameters define the data env).
        model: ``"none"``, ``"rasm"``, ``"rsgsm"`` or ``"rgsm"``.
        solver: ``"closed_form"`` or ``"exact"``.
        iterations: rival-gnostic rounds (``rgsm``).
        shared: one set of heads for all agents.
        hidden: hidden sizes of each per-signal MLP.
        checkpoint: a file written by :func:`~safe_marl.safety.pretrain.save_constraint_model`.
        finetune: keep pre-training a loaded checkpoint.
        pretrain: the pre-training schedule (thesis defaults when ``None``).
        save_to: where to write the trained model.
        progress: show progress bars.
        inputs: the model's input per agent, ``"state"`` ``(x, v)`` or ``"positions"`` ``x`` (DESIGN §6 row 10).
        init: the constraint model's initialisation, ``"default"`` or ``"thesis_code"`` (DESIGN §6 row 9).
        label: the name on the pre-training progress bar (default: ``model``).

    Returns:
        The layer (or ``None``) and the pre-training log (``None`` when nothing was trained).
    """
    if model not in CHOICES:
        raise ValueError(f"unknown safety model {model!r}; allowed: {', '.join(map(repr, CHOICES))}")
    if model == "none":
        return None, None
    constraint_model = ConstraintModel(
        model, env.n_agents, env.params.n_signals, hidden=hidden, shared=shared, inputs=inputs, init=init
    )
    layer = SafetyLayer(constraint_model, solver=solver, iterations=iterations)  # validates before training
    settings = pretrain or PretrainSettings()
    log = None
    if checkpoint is not None:
        load_constraint_model(constraint_model, checkpoint)
    if (checkpoint is None or finetune) and settings.epochs > 0:
        log = pretrain_constraint_model(constraint_model, data_env(env, settings), settings, progress, label)
        if settings.quality_steps > 0:
            log.quality = measure_quality(constraint_model, env, settings.quality_steps, seed=settings.seed + 1)
    if save_to is not None:
        save_constraint_model(constraint_model, Path(save_to), log)
    constraint_model.eval()
    return layer.to(env.device), log

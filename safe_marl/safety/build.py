"""Build a ready-to-use safety layer for an env: model, pre-training or checkpoint, solver."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from pathlib import Path

from torch import Tensor
from torchrl.envs import EnvBase

from safe_marl.contract import SafeEnvSpec, check_safe_env, metadata, require_action_dim
from safe_marl.safety.analytic import AnalyticSignalModel
from safe_marl.safety.joint_layer import JointSafetyLayer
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
from safe_marl.validation import require_flag, require_real

CHOICES = ("none", *MODELS, "joint")
SIGNAL_MODELS = ("learned", "analytic")


def layer_bounds(spec: SafeEnvSpec) -> tuple[float, float] | tuple[Tensor, Tensor]:
    """The action spec's bounds as the layers take them: two floats where every dim shares them, else ``(A,)``."""
    return spec.scalar_bounds or spec.bounds()


def build_safety_layer(
    env: EnvBase,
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
    signal_model: str = "learned",
    margin: float | None = None,
) -> tuple[SafetyLayer | JointSafetyLayer | None, PretrainLog | None]:
    """The safety layer of ``model`` for ``env``'s arena (``None`` for ``model="none"``).

    The constraint model is pre-trained on uniform-random data of the same arena, or loaded from
    ``checkpoint`` (and then pre-trained further only if ``finetune``); with ``save_to`` it is saved there.

    Args:
        env: the env the layer will act in (its arena parameters define the data env).
        model: ``"none"``, ``"rasm"``, ``"rsgsm"``, ``"rgsm"`` or ``"joint"`` (one projection of all agents'
            actions over ``rgsm``'s terms: :class:`~safe_marl.safety.joint_layer.JointSafetyLayer`).
        solver: ``"closed_form"`` (thesis eq. 2.8-2.9, one active constraint) or ``"exact"`` (a QP over every
            constraint and the action bounds); ignored by ``joint``.
        iterations: simultaneous correction rounds ``n`` of RGSM^n (``rgsm`` only).
        shared: one set of heads for all agents.
        hidden: hidden sizes of each per-signal MLP.
        checkpoint: a file written by :func:`~safe_marl.safety.pretrain.save_constraint_model`.
        finetune: keep pre-training a loaded checkpoint on the ``pretrain`` schedule.
        pretrain: the pre-training schedule (thesis defaults when ``None``).
        save_to: where to write the trained model (the training script sets one in the run directory).
        progress: show progress bars.
        inputs: the model's input per agent, ``"state"`` ``(x, v)`` or ``"positions"`` ``x`` (DESIGN §6 row 10).
        init: the constraint model's initialisation, ``"default"`` or ``"thesis_code"`` (hidden weights
            ``U(0, 1)``, as the original code: DESIGN §6 row 9).
        label: the name on the pre-training progress bar (default: ``model``).
        signal_model: ``"learned"`` (pre-trained MLPs) or ``"analytic"`` (the arena's exact linearisation,
            :class:`~safe_marl.safety.analytic.AnalyticSignalModel`: nothing is pre-trained, loaded or saved).
        margin: how far inside each row the correction aims (``>= 0``, in the signals' units); ``None``: the
            layer's own default (0 for the closed form and the exact solver; 1e-6 for the joint layer, against
            float32 rounding).

    Returns:
        The layer (or ``None``) and the pre-training log (``None`` when nothing was trained).

    Example:
        >>> import torch
        >>> from safe_marl.envs import ReachEnv
        >>> from safe_marl.safety import PretrainSettings, build_safety_layer
        >>> env = ReachEnv(n_agents=2, num_envs=4, seed=0)
        >>> tiny = PretrainSettings(epochs=1, steps_per_epoch=200, eval_steps=20, num_envs=20, quality_steps=0)
        >>> layer, log = build_safety_layer(env, model="joint", pretrain=tiny, progress=False)
        >>> td = env.reset()
        >>> mu = torch.ones(4, 2, 2)  # every agent heads for the corner (1, 1)
        >>> action, multiplier, infeasible = layer.correct(mu, td["agents", "state"], td["agents", "constraint"])
        >>> action.shape, multiplier.shape, infeasible.shape, len(log.eval)
        (torch.Size([4, 2, 2]), torch.Size([4, 2, 6]), torch.Size([4, 2]), 1)
        >>> bool((action.abs() <= 1).all())
        True
    """
    if model not in CHOICES:
        raise ValueError(f"unknown safety model {model!r}; allowed: {', '.join(map(repr, CHOICES))}")
    if signal_model not in SIGNAL_MODELS:
        raise ValueError(f"unknown signal model {signal_model!r}; allowed: {', '.join(map(repr, SIGNAL_MODELS))}")
    if checkpoint is not None and (isinstance(checkpoint, str) and not checkpoint
                                   or not isinstance(checkpoint, (str, os.PathLike))):
        raise ValueError(f"safety.checkpoint must be the path of a saved constraint model or null, got {checkpoint!r}")
    require_flag("safety.finetune", finetune)
    tight = {} if margin is None else {"margin": require_real("safety.margin", margin, 0.0)}
    if model == "none":
        return None, None
    kind = "rgsm" if model == "joint" else model  # the joint layer reads g and g^R: rgsm's terms
    spec = check_safe_env(env)
    low, high = layer_bounds(spec)  # the action spec's bounds: what the layers project onto
    if solver == "exact" and model != "joint":  # its active-set enumeration is written for the plane
        require_action_dim(spec, (2,), "safety.solver='exact'")
    if signal_model == "analytic":
        if metadata(env).arena_dt is None:
            raise ValueError(f"safety.signal_model='analytic' is the reach arena's exact linearisation; "
                             f"{type(env).__name__} has none: use safety.signal_model=learned")
        analytic = AnalyticSignalModel(kind, spec.n_agents, metadata(env).arena_dt)
        if model == "joint":  # both copies of a pair's separation row are the same row here
            return (JointSafetyLayer(analytic, dedupe=True, low=low, high=high, hard=spec.hard, **tight)
                    .to(env.device), None)
        return (SafetyLayer(analytic, solver=solver, iterations=iterations, low=low, high=high, **tight)
                .to(env.device), None)
    constraint_model = ConstraintModel(
        kind, spec.n_agents, spec.n_signals, hidden=hidden, shared=shared, inputs=inputs, init=init,
        state_dim=spec.state_dim, action_dim=spec.action_dim, position_dim=spec.position_dim,
    )
    if model == "joint":
        layer = JointSafetyLayer(constraint_model, low=low, high=high, hard=spec.hard, **tight)
    else:  # validates before training
        layer = SafetyLayer(constraint_model, solver=solver, iterations=iterations, low=low, high=high, **tight)
    settings = pretrain or PretrainSettings()
    log = None
    if checkpoint is not None:
        load_constraint_model(constraint_model, checkpoint)
    if (checkpoint is None or finetune) and settings.epochs > 0:
        log = pretrain_constraint_model(constraint_model, data_env(env, settings), settings, progress, label)
        # the arena only: it compares with the exact signal gradients
        if settings.quality_steps > 0 and metadata(env).arena_dt is not None:
            log.quality = measure_quality(constraint_model, env, settings.quality_steps, seed=settings.seed + 1,
                                          exposure=log.exposure)
        elif settings.quality_steps > 0:
            print(f"warning: safety.pretrain.quality_steps={settings.quality_steps}: the gradient-quality check "
                  f"needs the reach arena's exact signal gradients, which {type(env).__name__} does not have; "
                  "skipped (the pre-training's eval MSE per signal is logged)", file=sys.stderr)
    if save_to is not None:
        save_constraint_model(constraint_model, Path(save_to), log)
    constraint_model.eval()
    return layer.to(env.device), log

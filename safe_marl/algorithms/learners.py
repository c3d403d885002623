"""The one place that picks a learner from the ``loss`` choice and the algorithm's settings."""

from __future__ import annotations

from torchrl.envs import EnvBase

from safe_marl.algorithms.ddpg import DDPGAgents
from safe_marl.algorithms.settings import DDPGSettings, TD3Settings
from safe_marl.algorithms.torchrl_learner import TD3Agents, TorchRLAgents

LOSSES = ("fused", "torchrl")


def check_learner(settings: DDPGSettings, loss: str) -> None:
    """Refuse, in one line, a ``loss`` choice that does not exist or cannot train these settings.

    Args:
        settings: the learner's settings (:class:`DDPGSettings` or :class:`TD3Settings`).
        loss: ``"fused"`` or ``"torchrl"``.

    Raises:
        ValueError: an unknown ``loss``; ``TD3Settings`` without ``loss="torchrl"``; for ``"torchrl"``, a
            Lagrangian learner or ``replay`` other than ``"shared"`` (:meth:`TorchRLAgents.check`).
    """
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; allowed: {', '.join(map(repr, LOSSES))}")
    if isinstance(settings, TD3Settings) and loss != "torchrl":
        raise ValueError(f"algo=td3 trains on TorchRL's TD3Loss: it needs loss=torchrl, not loss={loss!r} (the "
                         "fused update is DDPG's)")
    if loss == "torchrl":
        TorchRLAgents.check(settings)


def build_learner(env: EnvBase, settings: DDPGSettings, loss: str = "fused") -> DDPGAgents | TorchRLAgents:
    """``loss="fused"``: :class:`DDPGAgents` (one hand-fused update for every agent, the fast path);
    ``"torchrl"``: :class:`TorchRLAgents` on TorchRL's ``DDPGLoss``, or :class:`TD3Agents` for
    :class:`TD3Settings` (``algo=td3``, which only that path has).

    Args:
        env: the env the learner trains in (for the observation and action specs).
        settings: the learner's settings.
        loss: ``"fused"`` or ``"torchrl"``.

    Returns:
        The learner, its networks on ``env.device``.

    Raises:
        ValueError: what :func:`check_learner` refuses.
    """
    check_learner(settings, loss)
    if loss == "fused":
        return DDPGAgents(env, settings)
    return TD3Agents(env, settings) if isinstance(settings, TD3Settings) else TorchRLAgents(env, settings)

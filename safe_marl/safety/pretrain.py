"""Pre-training of a constraint model on policy-oblivious data (thesis eq. 2.4), and its checkpoints."""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import RandomPolicy
from tqdm.auto import tqdm

from safe_marl.envs import ReachEnv
from safe_marl.safety.model import ConstraintModel
from safe_marl.validation import require_int, require_positive


@dataclass(frozen=True)
class PretrainSettings:
    """The thesis schedule: fresh uniform-random data every epoch, one pass over it, then an evaluation.

    Args:
        epochs: training epochs (0 skips pre-training).
        steps_per_epoch: env steps (transitions) collected for each epoch's training pass.
        eval_steps: fresh env steps collected after each epoch to measure the eval loss.
        batch_size: transitions per Adam step.
        lr: Adam learning rate.
        num_envs: envs stepped side by side while collecting (does not change the number of transitions).
        seed: seed of the data env.
    """

    epochs: int = 10
    steps_per_epoch: int = 6000
    eval_steps: int = 1500
    batch_size: int = 256
    lr: float = 1e-4
    num_envs: int = 200
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("steps_per_epoch", "eval_steps", "batch_size", "num_envs"):
            require_int(f"safety.pretrain.{name}", getattr(self, name))
        require_int("safety.pretrain.epochs", self.epochs, minimum=0)
        require_positive("safety.pretrain.lr", self.lr)


@dataclass
class PretrainLog:
    """Per-epoch, per-signal mean squared errors of the linear model: ``train[epoch][k]``, ``eval[epoch][k]``."""

    train: list[list[float]] = field(default_factory=list)
    eval: list[list[float]] = field(default_factory=list)


def collect_transitions(env: ReachEnv, steps: int) -> TensorDict:
    """``steps`` uniform-random transitions of ``env`` through a TorchRL collector.

    Returns:
        TensorDict of batch ``(T,)`` with ``state`` ``(T, N, 4)``, ``constraint`` and ``next_constraint``
        ``(T, N, K)``, ``action`` ``(T, N, 2)`` (as executed, i.e. clipped), ``T >= steps``.
    """
    frames = -(-steps // env.num_envs) * env.num_envs  # the collector needs a multiple of the env batch
    collector = Collector(
        env, RandomPolicy(env.full_action_spec), frames_per_batch=frames, total_frames=frames,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown(close_env=False)
    return TensorDict(
        {
            "state": batch["agents", "state"],
            "constraint": batch["agents", "constraint"],
            "action": batch["agents", "action"].clamp(-1.0, 1.0),
            "next_constraint": batch["next", "agents", "constraint"],
        },
        batch_size=batch.shape,
    )


def signal_errors(model: ConstraintModel, data: TensorDict) -> torch.Tensor:
    """Squared error of the linear prediction of the next signals: ``(T, N, K)``."""
    pred = model.predict(data["state"], data["constraint"], data["action"])
    return (pred - data["next_constraint"]).square()


def pretrain_constraint_model(
    model: ConstraintModel, env: ReachEnv, settings: PretrainSettings, progress: bool = True
) -> PretrainLog:
    """Fit ``model`` by Adam on fresh random transitions of ``env`` every epoch (loss: mean of eq. 2.4).

    Args:
        model: the constraint model, trained in place.
        env: a data env of the same arena (the torch backend is fast; its trajectories equal PyBullet's).
        settings: the schedule.
        progress: show a tqdm bar.

    Returns:
        The per-epoch, per-signal train and eval MSE.
    """
    log = PretrainLog()
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
    bar = tqdm(range(settings.epochs), desc=f"pre-training {model.kind}", disable=not progress, leave=False)
    for _ in bar:
        data = collect_transitions(env, settings.steps_per_epoch)
        data = data[torch.randperm(data.shape[0])]
        sums, batches = torch.zeros(model.n_signals), 0
        model.train()
        for batch in data.split(settings.batch_size):
            per_signal = signal_errors(model, batch).mean(dim=(0, 1))  # (K,)
            optimiser.zero_grad(set_to_none=True)
            per_signal.mean().backward()
            optimiser.step()
            sums += per_signal.detach()
            batches += 1
        log.train.append((sums / batches).tolist())
        log.eval.append(evaluate_constraint_model(model, env, settings.eval_steps).tolist())
        bar.set_postfix(eval_mse=f"{max(log.eval[-1]):.2e}")
    return log


@torch.no_grad()
def evaluate_constraint_model(model: ConstraintModel, env: ReachEnv, steps: int) -> torch.Tensor:
    """Per-signal MSE ``(K,)`` of ``model`` on ``steps`` fresh random transitions of ``env``."""
    model.eval()
    return signal_errors(model, collect_transitions(env, steps)).mean(dim=(0, 1))


def data_env(env_or_params: ReachEnv, settings: PretrainSettings) -> ReachEnv:
    """A torch-backend env of the same arena as ``env`` for collecting pre-training data."""
    params = dataclasses.asdict(env_or_params.params)
    return ReachEnv(num_envs=settings.num_envs, backend="torch", seed=settings.seed, **params)


def save_constraint_model(model: ConstraintModel, path: str | os.PathLike, log: PretrainLog | None = None) -> Path:
    """Write ``model`` (config, weights, pre-training log) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"config": model.config(), "state_dict": model.state_dict(),
               "log": dataclasses.asdict(log) if log is not None else None}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_constraint_model(model: ConstraintModel, path: str | os.PathLike) -> PretrainLog | None:
    """Load weights saved by :func:`save_constraint_model` into ``model`` (safely, ``weights_only=True``).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a constraint-model checkpoint, or was made for another model/agent count.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"safety checkpoint {str(path)!r} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        config, state = payload["config"], payload["state_dict"]
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"safety checkpoint {str(path)!r} is not a safe_marl constraint model ({exc})") from None
    expected = model.config()
    if config != expected:
        diff = ", ".join(f"{k}={config.get(k)!r} (expected {v!r})" for k, v in expected.items() if config.get(k) != v)
        raise ValueError(f"safety checkpoint {str(path)!r} was made for another model: {diff}")
    model.load_state_dict(state)
    log = payload.get("log")
    return PretrainLog(**log) if log else None

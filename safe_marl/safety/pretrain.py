"""Pre-training of a constraint model on policy-oblivious data (thesis eq. 2.4), and its checkpoints."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import RandomPolicy

from safe_marl.contract import metadata, random_action_bounds, spec_action_bounds
from safe_marl.diskio import atomic_file
from safe_marl.progress import progress_bar
from safe_marl.safety.model import ConstraintModel
from safe_marl.safety.quality import ModelQuality, gradient_quality
from safe_marl.stepping import StepPath
from safe_marl.validation import require_flag, require_int, require_lr, require_seed

BATCH_UNITS = ("env_step", "agent_step")
OPTIMISERS = ("joint", "per_signal")

ACTION = ("agents", "action")


@dataclass(frozen=True)
class PretrainSettings:
    """The thesis schedule: fresh uniform-random data every epoch, one pass over it, then an evaluation.

    The last four switches reproduce the original code (DESIGN §6 rows 8 and 11) and default to the text.

    Args:
        epochs: training epochs (0 skips pre-training).
        steps_per_epoch: env steps collected for each epoch's training pass (each holds all N agents' transitions).
        eval_steps: fresh env steps collected after each epoch to measure the eval loss.
        batch_size: transitions per Adam step, counted in units of ``batch_unit``.
        lr: Adam learning rate, in ``(0, 1]``.
        num_envs: envs stepped side by side while collecting. The number of transitions stays the same, but
            every collection starts from a reset, so each env gives the first ``steps_per_epoch / num_envs``
            steps after a spawn (200 envs: 30 steps each, the agents still well apart; 20 envs: 300 steps
            each, whole episodes, as one env gives).
        seed: seed of the data env.
        quality_steps: fresh env steps on which the trained model is compared with the exact gradients
            (:mod:`~safe_marl.safety.quality`; 0 skips it).
        shuffle: shuffle each epoch's data (``False``: sequential batches in collection order, as the code did).
        batch_unit: ``"env_step"`` (a batch row holds all N agents' transitions) or ``"agent_step"`` (one
            agent's transition, as the original code's buffer held; a batch is then ``batch_size / N`` env steps).
        optimiser: ``"joint"`` (one Adam on the mean of the per-signal losses) or ``"per_signal"`` (one Adam per
            signal on its own loss, as the code did). The heads share no parameters and Adam is elementwise, so
            ``per_signal`` runs as one Adam on the *sum* of the losses, which is the same thing; it differs from
            ``joint`` through Adam's ``eps`` only, which matters here: the losses are ~1e-7.
        post_step_positions: the model's input state holds the *next* state's positions (the original code's
            stored-observation bug, DESIGN §6 row 8), in the training pass and in the per-epoch eval loss.
        drop_last: skip each epoch's last batch when it is partial (the original code, DESIGN §6 row 22: 46
            batches of 256 agent transitions of 12000, not 47).
    """

    epochs: int = 10
    steps_per_epoch: int = 6000
    eval_steps: int = 1500
    batch_size: int = 256
    lr: float = 1e-4
    num_envs: int = 200
    seed: int = 0
    quality_steps: int = 3000
    shuffle: bool = True
    batch_unit: str = "env_step"
    optimiser: str = "joint"
    post_step_positions: bool = False
    drop_last: bool = False

    def __post_init__(self) -> None:
        for name in ("steps_per_epoch", "eval_steps", "batch_size", "num_envs"):
            require_int(f"safety.pretrain.{name}", getattr(self, name))
        for name in ("epochs", "quality_steps"):
            require_int(f"safety.pretrain.{name}", getattr(self, name), minimum=0)
        require_lr("safety.pretrain.lr", self.lr)
        require_seed("safety.pretrain.seed", self.seed)
        for name in ("shuffle", "post_step_positions", "drop_last"):
            require_flag(f"safety.pretrain.{name}", getattr(self, name))
        for name, allowed in (("batch_unit", BATCH_UNITS), ("optimiser", OPTIMISERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"unknown safety.pretrain.{name} {getattr(self, name)!r}; allowed: {', '.join(map(repr, allowed))}"
                )


@dataclass
class Exposure:
    """What the random transitions of a pre-training met: the failures and violations it cost, counted like
    training's (``train/violations_cumulative``, ``train/failures``), so a comparison can charge them to the layer.

    Attributes:
        env_steps: steps of the env batch times its envs (every collected transition row).
        agent_steps: ``env_steps * N``.
        violations: agent-steps with a positive cost (on VMAS: agent-steps in contact).
        cost: the summed cost.
        failures: episodes that ended terminated (a hard failure on the arena; a task's own end elsewhere).
    """

    env_steps: int = 0
    agent_steps: int = 0
    violations: int = 0
    cost: float = 0.0
    failures: int = 0

    def add(self, cost: torch.Tensor, terminated: torch.Tensor) -> None:
        """Count a collection: ``cost`` ``(T, B, N, 1)`` and ``terminated`` ``(T, B, 1)``."""
        self.env_steps += int(terminated.numel())
        self.agent_steps += int(cost.numel())
        self.violations += int((cost > 0).sum())
        self.cost += float(cost.double().sum())
        self.failures += int(terminated.sum())


@dataclass
class PretrainLog:
    """Per-epoch, per-signal mean squared errors of the linear model: ``train[epoch][k]``, ``eval[epoch][k]``.

    The model file does not keep ``exposure`` (it describes the run's data, not the model): the training script
    writes it to the run's ``pretrain.json``.

    Attributes:
        train: per epoch, the mean over its Adam steps of each signal's batch MSE (``K`` floats an epoch).
        eval: per epoch, each signal's MSE on fresh random transitions after it (``K`` floats an epoch).
        quality: the trained model against the arena's exact gradients (:class:`ModelQuality`), ``None`` where
            not measured.
        exposure: what every collection of the pre-training met (training and eval data, and the quality
            check's): :class:`Exposure`.
    """

    train: list[list[float]] = field(default_factory=list)
    eval: list[list[float]] = field(default_factory=list)
    quality: ModelQuality | None = None
    exposure: Exposure = field(default_factory=Exposure)

    def metrics(self) -> dict[str, float]:
        """The quality record ``safety/quality/...`` (empty when not measured); see :meth:`ModelQuality.metrics`.

        Returns:
            ``{"safety/quality/<field>/signal_<k>": value, ...}``, or ``{}`` without :attr:`quality`.
        """
        return self.quality.metrics() if self.quality is not None else {}


def collect_transitions(env: EnvBase, steps: int, exposure: Exposure | None = None) -> TensorDict:
    """``steps`` uniform-random transitions of ``env``, from a reset, on the lean step path.

    The actions are uniform in the env's random-action range (:func:`~safe_marl.contract.random_action_bounds`:
    the action spec's bounds, or what the env publishes; the arena's is ``[-1, 1]``, also where its unclipped
    spec declares ±1000), drawn from torch's global RNG as TorchRL's ``RandomPolicy`` draws them; finished envs
    reset as a collector resets them.
    The data equal those of :func:`collector_transitions`, TorchRL's collector with that policy
    (``tests/test_safety_model.py`` holds the two equal), at about a quarter of its per-step cost
    (``python scripts/bench_train.py --step-path``; the code protocol's pre-training steps 300 times per epoch:
    DESIGN §6 row 11).

    Args:
        env: the data env (batched over ``num_envs``; reset first).
        steps: transitions to collect, rounded up to whole steps of the env batch: ``ceil(steps / num_envs)``
            steps of every env.
        exposure: where given, the collection's violations and failures are added to it.

    Returns:
        TensorDict of batch ``(T,)`` with ``state`` and ``next_state`` ``(T, N, S)``, ``constraint`` and
            ``next_constraint`` ``(T, N, K)``, ``action`` ``(T, N, A)`` (as executed, i.e. clipped to the spec's
            bounds); ``T = ceil(steps / num_envs) num_envs >= steps``, env-major (each env's steps in time order; one
            env: plain time order). The arena: ``S = 4``, ``A = 2``.
    """
    path = StepPath(env, _no_policy)
    # TorchRL's collector runs its policy once when it is built (to learn its output keys), which draws one
    # action; so does this, so that the data equal the collector's, and every earlier run's
    torch.rand(env.num_envs, env.n_agents, env.full_action_spec[ACTION].shape[-1])
    path.reset()
    columns = {"state": [], "constraint": [], "action": [], "next_constraint": [], "next_state": []}
    costs, terminated = [], []
    for _ in range(-(-steps // env.num_envs)):
        step = path.step(random=True, explore=False)
        for name, values in columns.items():
            values.append(getattr(step, name))
        costs.append(step.cost), terminated.append(step.terminated)
    if exposure is not None:
        exposure.add(torch.stack(costs), torch.stack(terminated))
    # stacked outside inference mode: plain tensors, which the pre-training's autograd may save
    data = {name: torch.stack(values, dim=1).flatten(0, 1) for name, values in columns.items()}
    data["action"] = data["action"].clamp(*spec_action_bounds(env))
    return TensorDict(data, batch_size=data["state"].shape[:1])


def collector_transitions(env: EnvBase, steps: int) -> TensorDict:
    """:func:`collect_transitions` through TorchRL's ``Collector`` under a ``RandomPolicy`` uniform in the env's
    random-action range.

    The reference the lean collection is held to (the same data and random streams, tested) and the baseline of
    its benchmark; the same return value.
    """
    frames = -(-steps // env.num_envs) * env.num_envs  # the collector needs a multiple of the env batch
    shape = env.full_action_spec[ACTION].shape
    low, high = random_action_bounds(env)
    uniform = Composite(agents=Composite(action=Bounded(low.expand(shape), high.expand(shape), shape,
                                                        device=env.device), shape=shape[:-1]), shape=env.batch_size)
    collector = Collector(env, RandomPolicy(uniform), frames_per_batch=frames, total_frames=frames,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown(close_env=False)
    return TensorDict({"state": batch["agents", "state"], "constraint": batch["agents", "constraint"],
                       "action": batch["agents", "action"].clamp(*spec_action_bounds(env)),
                       "next_constraint": batch["next", "agents", "constraint"],
                       "next_state": batch["next", "agents", "state"]}, batch_size=batch.shape)


def _no_policy(observation: torch.Tensor) -> torch.Tensor:
    raise AssertionError("collect_transitions steps uniform random actions only")


def signal_errors(model: ConstraintModel, data: TensorDict) -> torch.Tensor:
    """Squared error of the linear prediction of the next signals: ``(T, N, K)``."""
    pred = model.predict(data["state"], data["constraint"], data["action"])
    return (pred - data["next_constraint"]).square()


def with_post_step_positions(data: TensorDict) -> TensorDict:
    """``data`` whose ``state`` holds the next state's positions and its own velocities (DESIGN §6 row 8)."""
    state = torch.cat((data["next_state"][..., :2], data["state"][..., 2:]), dim=-1)
    return data.clone(recurse=False).set("state", state)


def _batches(data: TensorDict, settings: PretrainSettings, n_agents: int):
    """Yield ``(rows, agent)`` per Adam step: env-step rows and ``agent=None``, or for ``batch_unit="agent_step"``
    the env step of each agent transition (repeated per agent in the batch) and that agent's index ``(B,)``."""
    size = settings.batch_size
    if settings.batch_unit == "env_step":
        order = torch.randperm(data.shape[0]) if settings.shuffle else None
        for batch in (data[order] if order is not None else data).split(size):
            if batch.shape[0] == size or not settings.drop_last:
                yield batch, None
        return
    flat = torch.randperm(data.shape[0] * n_agents) if settings.shuffle else torch.arange(data.shape[0] * n_agents)
    for idx in flat.split(size):  # row r = step r // N, agent r % N: time-major, as the code stored
        if idx.shape[0] == size or not settings.drop_last:
            yield data[idx // n_agents], idx % n_agents


def pretrain_constraint_model(
    model: ConstraintModel, env: EnvBase, settings: PretrainSettings, progress: bool = True, label: str | None = None
) -> PretrainLog:
    """Fit ``model`` by Adam on fresh random transitions of ``env`` every epoch (loss: mean of eq. 2.4).

    Args:
        model: the constraint model, trained in place.
        env: a data env of the same arena (the torch backend is fast; its trajectories equal PyBullet's).
        settings: the schedule.
        progress: show a tqdm bar.
        label: the bar's name, ``"pre-training <label>"`` (default: the model kind).

    Returns:
        The per-epoch, per-signal train and eval MSE.
    """
    log = PretrainLog()
    optimiser = torch.optim.Adam(model.parameters(), lr=settings.lr)
    bar = progress_bar(range(settings.epochs), desc=f"pre-training {label or model.kind}", enabled=progress,
                       leave=False)
    for _ in bar:
        data = collect_transitions(env, settings.steps_per_epoch, log.exposure)
        if settings.post_step_positions:
            data = with_post_step_positions(data)
        sums, batches = torch.zeros(model.n_signals), 0
        model.train()
        for batch, agent in _batches(data, settings, model.n_agents):
            errors = signal_errors(model, batch)  # (B, N, K)
            if agent is None:
                per_signal = errors.mean(dim=(0, 1))  # (K,)
            else:
                per_signal = errors[torch.arange(errors.shape[0]), agent].mean(dim=0)
            optimiser.zero_grad(set_to_none=True)
            (per_signal.mean() if settings.optimiser == "joint" else per_signal.sum()).backward()
            optimiser.step()
            sums += per_signal.detach()
            batches += 1
        log.train.append((sums / batches).tolist())
        log.eval.append(
            evaluate_constraint_model(model, env, settings.eval_steps, settings.post_step_positions,
                                      log.exposure).tolist()
        )
        bar.set_postfix(eval_mse=f"{max(log.eval[-1]):.2e}")
    return log


@torch.no_grad()
def evaluate_constraint_model(
    model: ConstraintModel, env: EnvBase, steps: int, post_step_positions: bool = False,
    exposure: Exposure | None = None,
) -> torch.Tensor:
    """Per-signal MSE of ``model``'s next-signal prediction on fresh random transitions of ``env``.

    Puts ``model`` in eval mode (and leaves it there); runs without gradients.

    Args:
        model: the constraint model.
        env: the data env (:func:`collect_transitions` resets it).
        steps: transitions to collect (:func:`collect_transitions`).
        post_step_positions: measure on states that hold the next state's positions (DESIGN §6 row 8), as the
            pre-training with that switch trains.
        exposure: where given, the collection is counted into it.

    Returns:
        ``(K,)``: each signal's squared error, averaged over transitions and agents.
    """
    model.eval()
    data = collect_transitions(env, steps, exposure)
    if post_step_positions:
        data = with_post_step_positions(data)
    return signal_errors(model, data).mean(dim=(0, 1))


def measure_quality(model: ConstraintModel, env: EnvBase, steps: int, seed: int = 0,
                    exposure: Exposure | None = None) -> ModelQuality:
    """:func:`~safe_marl.safety.quality.gradient_quality` of ``model`` on ``steps`` fresh random transitions.

    For the reach arena only (``safety_metadata.arena_dt``, :mod:`safe_marl.contract`). The data come from a fresh
    env of the task (``safety_metadata.make_env``: the arena's torch twin), with as many envs as make each run one
    episode
    length (``max_steps``): whole episodes, whatever the pre-training's ``num_envs``. A collection starts from
    a reset, so many envs would only show the first steps after a spawn, where the agents are well apart. The
    global torch RNG (the random policy draws from it) is restored afterwards, so measuring changes no later
    random draw of the run. Its collection is counted into ``exposure`` where given.

    Args:
        model: the constraint model to measure.
        env: the run's env; only its ``safety_metadata`` and ``max_steps`` are read.
        steps: fresh transitions to measure on, over ``ceil(steps / max_steps)`` envs.
        seed: the seed of the fresh env.
        exposure: where given, the collection is counted into it.

    Returns:
        The :class:`ModelQuality` per signal (:func:`~safe_marl.safety.quality.gradient_quality`).

    Raises:
        ValueError: ``env`` publishes no ``arena_dt`` or no ``make_env`` (not the reach arena).
    """
    meta = metadata(env)
    if meta.arena_dt is None or meta.make_env is None:
        raise ValueError(f"the gradient-quality check needs the reach arena's exact signal gradients, which "
                         f"{type(env).__name__} does not have")
    num_envs = -(-steps // env.max_steps)
    with torch.random.fork_rng(devices=[]):
        data = collect_transitions(meta.make_env(num_envs, seed), steps, exposure)
    return gradient_quality(model, data, meta.arena_dt)


def data_env(env, settings: PretrainSettings):
    """The env pre-training collects from: a fresh env of ``env``'s task with ``settings.num_envs`` envs and
    ``settings.seed`` (the env's ``safety_metadata.make_env``, :mod:`safe_marl.contract`), or ``env`` itself
    where it publishes no factory."""
    make = metadata(env).make_env
    return env if make is None else make(settings.num_envs, settings.seed)


def save_constraint_model(model: ConstraintModel, path: str | os.PathLike, log: PretrainLog | None = None) -> Path:
    """Write ``model`` (config, weights, pre-training log) atomically to ``path``.

    The file is a ``torch.save`` dict ``{"config", "state_dict", "log"}`` that :func:`load_constraint_model` reads;
    the log keeps ``train``, ``eval`` and ``quality``, not the exposure. Missing parent folders are made.

    Args:
        model: the constraint model.
        path: the file to write (replaced in one rename where it exists).
        log: the pre-training log to keep beside the weights, or ``None``.

    Returns:
        ``path`` as a ``Path``.

    Raises:
        safe_marl.diskio.WriteFailed: the disk refused the write (full, over quota, failing); ``path`` is left
            as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fit = None if log is None else {k: v for k, v in dataclasses.asdict(log).items() if k != "exposure"}
    payload = {"config": model.config(), "state_dict": model.state_dict(), "log": fit}
    # a name of its own, created by torch.save with the umask's mode like every other run file (mkstemp makes 0600)
    with atomic_file(path, "the safety model", unique=True,
                     needed=sum(t.numel() * t.element_size() for t in payload["state_dict"].values())) as tmp:
        torch.save(payload, tmp)
    return path


def load_constraint_model(model: ConstraintModel, path: str | os.PathLike) -> PretrainLog | None:
    """Load weights saved by :func:`save_constraint_model` into ``model`` (safely, ``weights_only=True``).

    A file from before ``safety.inputs`` is read as ``inputs="state"``.

    Args:
        model: the constraint model to load into, in place; its :meth:`~ConstraintModel.config` must match the
            file's.
        path: the file.

    Returns:
        The pre-training log saved with the weights (its ``exposure`` empty), or ``None`` where none was saved.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a constraint-model checkpoint, or was made for another model/agent count,
            or for other state or action sizes.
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
    config = {"inputs": "state", **config}  # checkpoints older than ``safety.inputs`` hold full states
    if config != expected:
        diff = ", ".join(f"{k}={config.get(k)!r} (expected {v!r})" for k, v in expected.items() if config.get(k) != v)
        raise ValueError(f"safety checkpoint {str(path)!r} was made for another model: {diff}")
    own = model.state_dict()
    wrong = [f"{k} {tuple(v.shape)} (expected {tuple(own[k].shape)})" for k, v in state.items()
             if k in own and tuple(v.shape) != tuple(own[k].shape)]
    if wrong:  # the same config over other state or action sizes
        raise ValueError(f"safety checkpoint {str(path)!r} was made for other state or action sizes: {', '.join(wrong)}")
    model.load_state_dict(state)
    log = payload.get("log")
    if not log:
        return None
    quality = log.pop("quality", None)
    return PretrainLog(**log, quality=ModelQuality(**quality) if quality else None)

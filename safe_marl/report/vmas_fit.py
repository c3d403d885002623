"""The constraint model's fit on a VMAS run, measured afresh (docs/results/vmas.md).

The model is rebuilt from its file's ``config`` (sizes from an env built from the run's plain ``config.env``
settings, by name, not instantiated from the file; weights read with ``weights_only=True``) and scored on new
uniform-random transitions, per signal ``k``,

    R²_k = 1 - mean((ĉ'_k - c'_k)²) / var(c'_k - c_k),     ĉ' = c + g^T a [+ g^R^T a^R]

over every agent and step: the share of the one-step change of signal ``k`` the linear model explains. The
reference "no change" (``ĉ' = c``) scores ``1 - mean(Δ²) / var(Δ) <= 0``. On navigation every signal is a rival
row, so signal ``k`` of agent ``i`` is its ``k``-th rival (:func:`~safe_marl.contract.rival_index`), pooled
over agents.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict

from safe_marl.contract import SafeEnvSpec, check_safe_env
from safe_marl.report.runs import Run
from safe_marl.safety import ConstraintModel, collect_transitions, load_constraint_model

MODEL_KIND = {"rsgsm": "rsgsm", "joint": "rgsm"}  # the joint layer reads rgsm's g and g^R
ENV_KEYS = ("scenario", "n_agents", "num_envs", "max_steps", "margin", "lookahead", "contact", "scenario_kwargs")
FIT_ENV_SEED, FIT_TORCH_SEED = 10_007, 1234  # fresh data: no run's env seed (seed, seed + 1) nor pre-training's
FIT_STEPS = 6400  # 200 steps per env over pre-training's 32 envs: the spread of states it trained on
MODEL_FILE = "safety_model.pt"


@dataclass(frozen=True)
class SignalFit:
    """A run's constraint model on fresh random transitions, per signal: R², the no-change reference's R², the
    MSE; beside them the pre-training's last eval MSE (from the metrics)."""

    kind: str
    r2: tuple[float, ...]
    still: tuple[float, ...]
    mse: tuple[float, ...]
    pretrain_mse: tuple[float, ...]


@torch.no_grad()
def signal_r2(model, data: TensorDict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per signal over every step and agent: the model's R², the no-change prediction's R², the model's MSE.

    Args:
        model: anything with ``predict(state, constraint, action) -> (T, N, K)``.
        data: ``state`` ``(T, N, S)``, ``constraint``, ``next_constraint`` ``(T, N, K)``, ``action`` ``(T, N, A)``.

    Returns:
        three ``(K,)`` tensors.
    """
    c, c_next = data["constraint"].double(), data["next_constraint"].double()
    pred = model.predict(data["state"], data["constraint"], data["action"]).double()
    change = (c_next - c).flatten(0, 1)  # (T N, K)
    var = change.var(dim=0, unbiased=False)
    mse = (pred - c_next).square().flatten(0, 1).mean(dim=0)
    return 1 - mse / var, 1 - change.square().mean(dim=0) / var, mse


def env_settings(run: Run) -> dict:
    """The run's plain env settings (``run.json``'s ``config.env``), by name."""
    env = (run.info.get("config") or {}).get("env") or {}
    missing = [k for k in ENV_KEYS if k not in env]
    if missing:
        raise ValueError(f"{run.path}/run.json: config.env lacks {', '.join(missing)}; the model fit rebuilds the "
                         "env from them")
    return {k: env[k] for k in ENV_KEYS}


def make_env(settings: dict, num_envs: int, seed: int):
    """A :class:`~safe_marl.envs.vmas_tasks.SafeVmasEnv` from plain settings, each passed by name."""
    from safe_marl.envs.vmas_tasks import SafeVmasEnv

    try:
        return SafeVmasEnv(scenario=settings["scenario"], n_agents=settings["n_agents"], num_envs=num_envs,
                           max_steps=settings["max_steps"], seed=seed, margin=settings["margin"],
                           lookahead=settings["lookahead"], contact=settings["contact"],
                           scenario_kwargs=dict(settings["scenario_kwargs"] or {}))
    except ImportError as exc:
        raise ValueError(f"the constraint-model fit steps the VMAS task: {exc}") from None
    except TypeError as exc:  # a scenario keyword VMAS does not take
        raise ValueError(f"config.env {settings}: {exc}") from None


class FreshData:
    """Fresh uniform-random transitions per env setting, collected once and shared by every model judged on it."""

    def __init__(self, steps: int = FIT_STEPS):
        self.steps = steps
        self._held: dict[str, tuple[SafeEnvSpec, TensorDict]] = {}

    def __call__(self, settings: dict, num_envs: int) -> tuple[SafeEnvSpec, TensorDict]:
        key = json.dumps([settings, num_envs], sort_keys=True)
        if key not in self._held:
            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # as the runs step (threads=1): VMAS's small ops only contend for more
            try:
                with torch.random.fork_rng(devices=[]):  # leaves the caller's random stream as it was
                    env = make_env(settings, num_envs, FIT_ENV_SEED)
                    torch.manual_seed(FIT_TORCH_SEED)
                    self._held[key] = (check_safe_env(env), collect_transitions(env, self.steps))
                    env.close()
            finally:
                torch.set_num_threads(threads)
        return self._held[key]


def load_model(path: Path, spec: SafeEnvSpec) -> ConstraintModel:
    """The model in ``path`` rebuilt from its ``config`` over the env's sizes, weights loaded (weights only)."""
    try:
        config = torch.load(path, map_location="cpu", weights_only=True)["config"]
        model = ConstraintModel(str(config["kind"]), int(config["n_agents"]), int(config["n_signals"]),
                                hidden=list(config["hidden"]), shared=bool(config["shared"]),
                                inputs=str(config.get("inputs", "state")), state_dim=spec.state_dim,
                                action_dim=spec.action_dim, position_dim=spec.position_dim)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise ValueError(f"{path}: not a constraint model ({exc!r})") from None
    if (model.n_agents, model.n_signals) != (spec.n_agents, spec.n_signals):
        raise ValueError(f"{path}: a model of {model.n_agents} agents x {model.n_signals} signals; the run's env "
                         f"has {spec.n_agents} x {spec.n_signals}")
    try:
        load_constraint_model(model, path)  # checks the config and the shapes, loads with weights_only=True
    except RuntimeError as exc:  # load_state_dict: keys missing or unexpected
        raise ValueError(f"{path}: its weights do not fit its config ({str(exc).splitlines()[0]})") from None
    return model.eval()


def model_fit(run: Run, fresh: FreshData) -> SignalFit | None:
    """The fit of a layered run's constraint model (``None`` for a run without ``safety_model.pt``)."""
    path = run.path / MODEL_FILE
    if not path.is_file():
        return None
    settings = env_settings(run)
    pretrain = ((run.info.get("config") or {}).get("safety") or {}).get("pretrain") or {}
    spec, data = fresh(settings, int(pretrain.get("num_envs", settings["num_envs"])))
    model = load_model(path, spec)
    if model.kind != MODEL_KIND.get(run.setting, model.kind):
        raise ValueError(f"{path}: a {model.kind!r} model in a {run.setting!r} run, which uses "
                         f"{MODEL_KIND[run.setting]!r}")
    r2, still, mse = signal_r2(model, data)
    logged = tuple(run.final(f"safety/pretrain/eval_loss/signal_{k}") for k in range(model.n_signals))
    return SignalFit(model.kind, *(tuple(map(float, t)) for t in (r2, still, mse)), logged)

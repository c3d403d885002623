"""A run's recorded settings (``run.json``): written atomically, compared on resume, named for people.

The settings are the composed config as plain JSON (no ``_target_``s): what a resumed run must match and what
``scripts/render.py`` rebuilds the env, the learner and the safety layer from, without running anything a file
names.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from safe_marl import diskio

# The Lagrangian baseline's switches and the study's logging (issue 32), at the value every run before them had.
ISSUE_32_SETTINGS = {"algo.failure_cost": 0.0, "algo.failure_absorbing": False, "algo.cost_loss_function": None,
                     "algo.lambda_normalise": False, "algo.lambda_every": None, "algo.lambda_window": None,
                     "algo.lambda_warmup": 0, "train.eval_noisy": False, "train.cost_units": False}
# Settings a resumed run may change; every other recorded setting must equal the checkpoint's.
RESUME_MAY_CHANGE = ("train.epochs", "train.checkpoint_every", "train.keep_checkpoints", "train.log_every", "device",
                     "threads", "update_threads", "progress", "logger", "study", "resume")
# Settings added after runs were recorded, with the value those runs had: a run recorded before a setting existed
# ran with its default (loss.kind: every run before loss=torchrl trained on the fused update).
ADDED_LATER = {"loss.kind": "fused", "env.respawn_order": "after_reward", "train.eval_observation": "fresh",
               "train.eval_env": "separate", "train.eval_both": False, "algo.update_start": "buffer",
               "safety.pretrain.drop_last": False, "safety.margin": None, **ISSUE_32_SETTINGS}
# Settings added after the behaviour fingerprints (safe_marl/fingerprint.py) existed, at the value every run
# before them had: a config's digest leaves them out while they hold it, so a new knob at its neutral value
# orphans no result (scripts/golden.py).
FINGERPRINT_NEUTRAL = {"safety.margin": None, **ISSUE_32_SETTINGS}
# The families of DESIGN §6 rows that conf/protocol switches between text and code; run.json records each choice.
FAMILIES = ("reward", "clipping", "geometry", "observation", "stored_observation", "init", "safety_model", "learner",
            "evaluation")
# Keys that say how Hydra builds an object, not what it is.
_HYDRA_KEYS = ("_target_", "_partial_", "_convert_", "_recursive_", "_args_")


def plain_settings(config: dict) -> dict:
    """``config`` (a resolved, plain-container config) without Hydra's build keys, recursively."""
    if isinstance(config, dict):
        return {k: plain_settings(v) for k, v in config.items() if k not in _HYDRA_KEYS}
    if isinstance(config, (list, tuple)):
        return [plain_settings(v) for v in config]
    return config


def flatten(settings: dict, prefix: str = "") -> dict[str, object]:
    """Nested dicts as ``{"a.b.c": value}`` (lists stay values)."""
    out: dict[str, object] = {}
    for key, value in settings.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def resume_mismatches(recorded: dict, current: dict, may_change: tuple[str, ...] = RESUME_MAY_CHANGE) -> list[str]:
    """``"key=old (now new)"`` for every setting that differs between a checkpoint's run and this one."""
    old, new = flatten(recorded), flatten(current)
    old, new = ({**ADDED_LATER, **settings} for settings in (old, new))  # absent: the value before it existed
    free = lambda key: any(key == p or key.startswith(p + ".") for p in may_change)  # noqa: E731
    unset = "<unset>"
    return [f"{k}={old.get(k, unset)} (now {new.get(k, unset)})" for k in sorted(set(old) | set(new))
            if not free(k) and old.get(k, unset) != new.get(k, unset)]


def setting_name(preset: str, solver: str | None = None, iterations: int | None = None,
                 signal_model: str | None = None) -> str:
    """A safety preset's name, plus the solver / iterations when they differ from what the name implies.

    Preset names imply their values: ``rgsm3`` is 3 iterations, ``*_exact`` the exact solver, any other name
    ``closed_form`` and 1 iteration. So ``rgsm`` with ``iterations=3 solver=exact`` is ``rgsm-exact-it3``,
    while the preset ``rgsm3`` stays ``rgsm3``. The analytic signal model adds ``-analytic`` (``joint-analytic``).
    """
    match = re.fullmatch(r"(.*?)(\d*)(?:_(exact|closed_form))?", preset)
    implied_iterations = int(match.group(2)) if match.group(2) else 1
    implied_solver = match.group(3) or "closed_form"
    name = preset
    if solver is not None and solver != implied_solver:
        name += f"-{solver}"
    if iterations is not None and int(iterations) != implied_iterations:
        name += f"-it{int(iterations)}"
    if signal_model == "analytic" and "analytic" not in preset:
        name += "-analytic"
    return name


TORCHRL_ONLY = ("td3",)  # algo presets that run on loss=torchrl only


def algo_name(preset: str, lagrangian: bool | None = None, cost_limit: float | None = None,
              cost: str | None = None, loss: str | None = None) -> str:
    """An algo preset's name, plus a Lagrangian learner's cost limit and cost kind (``iddpg_lag-d7.5``,
    ``maddpg_lag-d1-failure``) and ``-torchrl`` for a DDPG learner on TorchRL's losses (``iddpg-torchrl``; TD3
    has no other path): runs that differ only in them must not share a name."""
    name = preset
    if lagrangian:
        name = f"{preset}-d{float(cost_limit):g}" + (f"-{cost}" if cost not in (None, "violations") else "")
    if loss not in (None, "fused") and preset not in TORCHRL_ONLY:
        name += f"-{loss}"
    return name


def protocol_variant(protocol: dict[str, str]) -> str:
    """A protocol variant's name for folders, run names and wandb: ``text``, ``code``, or the majority protocol
    and the families that differ from it, ``code-reward_text`` (the report writes it ``code, reward=text``).

    Args:
        protocol: ``{family: "text" | "code"}`` (``run.json``'s ``"protocol"``); a missing family is ``text``.
    """
    choice = {family: str(protocol.get(family, "text")) for family in FAMILIES}
    base = "code" if sum(v == "code" for v in choice.values()) * 2 > len(FAMILIES) else "text"
    return "-".join([base, *(f"{family}_{v}" for family, v in choice.items() if v != base)])


def protocol_suffix(choices) -> str:
    """``"__<variant>"`` for a run folder or run name (:func:`protocol_variant`), ``""`` for plain ``text``.

    Args:
        choices: Hydra's config group choices (``hydra:runtime.choices``), with ``protocol/<family>`` entries.
    """
    variant = protocol_variant({family: choices.get(f"protocol/{family}") or "text" for family in FAMILIES})
    return "" if variant == "text" else f"__{variant}"


def write_json_atomic(path: str | os.PathLike, obj, what: str = "the run's settings") -> Path:
    """Write ``obj`` as JSON to a new file next to ``path``, then rename it over ``path`` (never a half file); a
    refused write raises :class:`~safe_marl.diskio.WriteFailed` naming ``what``."""
    return diskio.write_json_atomic(path, obj, what)


def code_version() -> dict:
    """The package version and, in a git checkout, its commit and whether the tree had uncommitted changes."""
    import subprocess

    from safe_marl._version import __version__

    root = Path(__file__).resolve().parents[2]
    version = {"package": __version__, "commit": None, "dirty": None}
    try:
        git = lambda *args: subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,  # noqa: E731
                                           timeout=10, check=True).stdout.strip()
        version["commit"] = git("rev-parse", "HEAD")
        version["dirty"] = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        pass  # not a git checkout (an installed wheel) or no git: the package version alone
    return version

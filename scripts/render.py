"""Render a trained policy in the PyBullet arena (headless) to a GIF or MP4, like the thesis's figure 3.2.

    python scripts/render.py outputs/default/<run>                  # the run's last checkpoint -> <run>/policy.gif
    python scripts/render.py <run>/checkpoints/epoch_005 --steps 300 --out policy.mp4 --seed 3
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from safe_marl.algorithms import DDPGAgents, DDPGSettings
from safe_marl.cli import user_errors_exit
from safe_marl.envs import ReachEnv
from safe_marl.envs.params import ArenaParams
from safe_marl.safety import PretrainSettings, build_safety_layer
from safe_marl.training.checkpoint import SETTINGS_FILE, STATE_FILE, checkpoint_dirs, read_checkpoint

FORMATS = (".gif", ".mp4")
# Recorded safety settings that concern pre-training, not the layer a checkpoint's weights go into.
_PRETRAIN_ONLY = ("pretrain", "checkpoint", "finetune", "save_to")


def _known(fn, kwargs: dict, what: str, extra: tuple[str, ...] = ()) -> dict:
    """``kwargs`` if ``fn`` takes every one of them (named parameters, or ``extra`` for its ``**kwargs``); a
    recorded setting it does not know is refused, not run."""
    parameters = inspect.signature(fn).parameters.values()
    allowed = [p.name for p in parameters if p.name not in ("self", "env") and p.kind != p.VAR_KEYWORD]
    allowed += [name for name in extra if name not in allowed]
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise ValueError(f"run settings: unknown {what} setting(s) {', '.join(map(repr, unknown))}; allowed: "
                         f"{', '.join(allowed)}")
    return kwargs


def load_policy(checkpoint_path: Path, seed: int, size: int):
    """The env (PyBullet backend, one arena) and the trained policy of the checkpoint at ``checkpoint_path``.

    Everything is rebuilt from the typed settings the run recorded (``run.json``, JSON) by this code's own
    constructors; nothing in the run folder names what is built, so reading it runs no code.
    """
    checkpoint = read_checkpoint(checkpoint_path)
    if checkpoint.settings is None or not isinstance(checkpoint.settings.get("config"), dict):
        raise FileNotFoundError(f"checkpoint {str(checkpoint.directory)!r} has no recorded settings ({SETTINGS_FILE})")
    config = checkpoint.settings["config"]
    try:
        env_kwargs = {**dict(config["env"]), "backend": "pybullet", "num_envs": 1, "device": "cpu", "seed": seed,
                      "render_mode": None, "render_size": [size, size]}
        algo_kwargs, safety_kwargs = dict(config["algo"]), dict(config["safety"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"run settings of {str(checkpoint.directory)!r} lack env/algo/safety ({exc})") from None
    arena = tuple(f.name for f in dataclasses.fields(ArenaParams))  # ReachEnv takes these as **arena
    env = ReachEnv(**_known(ReachEnv.__init__, env_kwargs, "env", extra=arena))
    agents = DDPGAgents(env, DDPGSettings(**_known(DDPGSettings, algo_kwargs, "algo")))
    layer_kwargs = {k: v for k, v in safety_kwargs.items() if k not in _PRETRAIN_ONLY}
    safety, _ = build_safety_layer(env, **_known(build_safety_layer, layer_kwargs, "safety"),
                                   pretrain=PretrainSettings(epochs=0), progress=False)
    agents.load_state_dict(checkpoint.state["agents"])
    if safety is not None:
        safety.model.load_state_dict(checkpoint.state["safety_model"])
    agents.start.random.fill_(False)
    return env, agents.policy(safety)


def check_writer(out: Path) -> None:
    """Fail before rendering when ``out``'s format cannot be written here."""
    if out.suffix not in FORMATS:
        raise ValueError(f"unknown video format {out.suffix!r}; allowed: {', '.join(FORMATS)}")
    if out.suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ValueError("writing .mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg (or write a .gif)") \
                from None


def check_checkpoint(path: Path) -> None:
    """Fail in render's own words when ``path`` is neither a checkpoint nor a run directory with checkpoints."""
    hint = "give a run directory or one of its checkpoints/epoch_*"
    if not path.exists():
        raise FileNotFoundError(f"checkpoint path {str(path)!r} does not exist: {hint}")
    if not (path / STATE_FILE).is_file() and not (path.is_dir() and checkpoint_dirs(path)):
        raise FileNotFoundError(f"{str(path)!r} is neither a checkpoint directory (with {STATE_FILE}) nor a run "
                                f"directory with checkpoints: {hint}")


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


class OneLineParser(argparse.ArgumentParser):
    """Argument errors as one line ``error: ...`` and exit status 2, like every other user error."""

    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="a checkpoint directory, or a run directory (its last one)")
    parser.add_argument("--out", type=Path, default=None, help="output .gif or .mp4 (default: <run>/policy.gif)")
    parser.add_argument("--steps", type=positive_int, default=300, help="env steps to render (an episode is 300)")
    parser.add_argument("--fps", type=positive_int, default=30, help="frames per second of the video")
    parser.add_argument("--size", type=positive_int, default=320, help="frame height and width in pixels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out = args.out or (args.checkpoint / "policy.gif" if not (args.checkpoint / STATE_FILE).is_file()
                       else args.checkpoint.parent.parent / "policy.gif")
    check_writer(out)
    check_checkpoint(args.checkpoint)
    env, policy = load_policy(args.checkpoint, args.seed, args.size)
    frames, td = [], env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in tqdm(range(args.steps), desc="rendering", leave=False):
            frames.append(env.render())
            td = env.step_and_maybe_reset(policy(td))[1]
    env.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".gif":
        imageio.mimsave(out, frames, duration=1000 / args.fps, loop=0)
    else:
        imageio.mimsave(out, frames, fps=args.fps)
    print(f"{len(frames)} frames ({np.asarray(frames[0]).shape[1]}x{np.asarray(frames[0]).shape[0]}) -> {out}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

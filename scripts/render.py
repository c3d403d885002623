"""Render a trained policy in the PyBullet arena (headless) to a GIF or MP4, like the thesis's figure 3.2.

    python scripts/render.py outputs/default/<run>                  # the run's last checkpoint -> <run>/policy.gif
    python scripts/render.py <run>/checkpoints/epoch_005 --steps 300 --out policy.mp4 --seed 3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from safe_marl.algorithms import DDPGAgents
from safe_marl.cli import user_errors_exit
from safe_marl.safety import PretrainSettings
from safe_marl.training.checkpoint import STATE_FILE, resolve_checkpoint

FORMATS = (".gif", ".mp4")


def load_policy(checkpoint: Path, seed: int, size: int):
    """The env (PyBullet backend, one arena) and the trained policy of the run that wrote ``checkpoint``."""
    run_dir = checkpoint.parent.parent
    config = run_dir / ".hydra" / "config.yaml"
    if not config.is_file():
        raise FileNotFoundError(f"no run config {str(config)!r} next to checkpoint {str(checkpoint)!r}")
    cfg = OmegaConf.load(config)
    env = instantiate(cfg.env, backend="pybullet", num_envs=1, device="cpu", seed=seed, render_size=[size, size])
    agents = DDPGAgents(env, instantiate(cfg.algo))
    safety, _ = instantiate(cfg.safety)(env, checkpoint=None, pretrain=PretrainSettings(epochs=0), progress=False)
    state = torch.load(checkpoint / STATE_FILE, map_location="cpu", weights_only=True)
    agents.load_state_dict(state["agents"])
    if safety is not None:
        safety.model.load_state_dict(state["safety_model"])
    agents.start.random.fill_(False)
    return env, agents.policy(safety)


@user_errors_exit
def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="a checkpoint directory, or a run directory (its last one)")
    parser.add_argument("--out", type=Path, default=None, help="output .gif or .mp4 (default: <run>/policy.gif)")
    parser.add_argument("--steps", type=int, default=300, help="env steps to render (an episode is 300)")
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--size", type=int, default=320, help="frame height and width in pixels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    checkpoint = resolve_checkpoint(args.checkpoint)
    out = args.out or checkpoint.parent.parent / "policy.gif"
    if out.suffix not in FORMATS:
        raise ValueError(f"unknown video format {out.suffix!r}; allowed: {', '.join(FORMATS)}")
    env, policy = load_policy(checkpoint, args.seed, args.size)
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
        try:
            imageio.mimsave(out, frames, fps=args.fps)
        except (ImportError, ValueError, RuntimeError) as exc:
            raise ValueError(f"writing {out.suffix} needs imageio-ffmpeg (pip install imageio-ffmpeg): {exc}") from None
    print(f"{len(frames)} frames ({np.asarray(frames[0]).shape[1]}x{np.asarray(frames[0]).shape[0]}) -> {out}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

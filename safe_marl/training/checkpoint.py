"""Atomic, self-describing training checkpoints: one directory per epoch.

``<dir>/state.pt`` holds networks, optimisers, the safety model, counters and RNG states (loaded with
``weights_only=True``); ``<dir>/buffer`` and ``<dir>/carrier`` hold the replay buffer content and the
collector's in-flight step as TensorDict memory maps; ``<dir>/metrics.jsonl`` the metrics logged so far. The
directory is written under a temporary name and renamed, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

STATE_FILE = "state.pt"


def save_checkpoint(
    directory: str | os.PathLike,
    state: dict,
    buffer: TensorDictBase | None,
    carrier: TensorDictBase,
    metrics_file: str | os.PathLike,
) -> Path:
    """Write a checkpoint to ``directory`` atomically (replacing an older one of the same name)."""
    directory = Path(directory)
    tmp = directory.with_name(directory.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    torch.save(state, tmp / STATE_FILE)
    if buffer is not None and buffer.numel() > 0:
        buffer.memmap(tmp / "buffer", num_threads=0)
    carrier.memmap(tmp / "carrier", num_threads=0)
    shutil.copyfile(metrics_file, tmp / "metrics.jsonl")
    if directory.exists():
        old = directory.with_name(directory.name + ".old")
        os.replace(directory, old)
        os.replace(tmp, directory)
        shutil.rmtree(old)
    else:
        os.replace(tmp, directory)
    return directory


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """A checkpoint directory from ``path``: the directory itself, or the latest one under a run's ``checkpoints``."""
    path = Path(path)
    if (path / STATE_FILE).is_file():
        return path
    candidates = sorted((path / "checkpoints").glob("epoch_*[0-9]")) if path.is_dir() else []
    candidates = [c for c in candidates if (c / STATE_FILE).is_file()]
    if not candidates:
        raise FileNotFoundError(
            f"resume={str(path)!r} is neither a checkpoint directory (with {STATE_FILE}) nor a run directory "
            "with checkpoints/epoch_*"
        )
    return candidates[-1]


def load_checkpoint(path: str | os.PathLike) -> tuple[dict, TensorDictBase | None, TensorDictBase, Path]:
    """Read a checkpoint: ``(state, buffer content or None, carrier, metrics file)``."""
    directory = resolve_checkpoint(path)
    try:
        state = torch.load(directory / STATE_FILE, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - an unreadable file is a user error
        raise ValueError(f"resume checkpoint {str(directory)!r} cannot be read ({exc})") from None
    buffer = TensorDict.load_memmap(directory / "buffer").clone() if (directory / "buffer").exists() else None
    carrier = TensorDict.load_memmap(directory / "carrier").clone()
    return state, buffer, carrier, directory / "metrics.jsonl"

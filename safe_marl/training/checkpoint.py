"""Atomic, self-describing training checkpoints: one directory per epoch, read without running any code.

``<dir>/state.pt`` holds networks, optimisers, the safety model, counters and RNG states (tensors and plain
containers only, read with ``weights_only=True``); ``<dir>/buffer`` (newest checkpoint only) and
``<dir>/carrier`` hold the replay buffer content and the collector's in-flight step as TensorDict memory maps
(read with ``allow_pickle=False``); ``<dir>/metrics.jsonl`` the metrics logged so far and ``<dir>/run.json``
the run's recorded settings (JSON). The directory is written under a temporary name and renamed, so a crash
never leaves a half-written checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

STATE_FILE = "state.pt"
SETTINGS_FILE = "run.json"
_PREFIX = "epoch_"


def save_checkpoint(
    directory: str | os.PathLike,
    state: dict,
    buffer: TensorDictBase | None,
    carrier: TensorDictBase,
    metrics_file: str | os.PathLike,
    settings_file: str | os.PathLike | None = None,
) -> Path:
    """Write a checkpoint to ``directory`` atomically (replacing an older one of the same name).

    Args:
        directory: the checkpoint directory (``<run>/checkpoints/epoch_NNN``).
        state: tensors and plain containers (``torch.save``; must load with ``weights_only=True``).
        buffer: the replay buffer content, or ``None``.
        carrier: the collection loop's in-flight step data (tensors only).
        metrics_file: the run's metrics file, copied as it is now.
        settings_file: the run's recorded settings (``run.json``), copied; resume checks against it.
    """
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
    if settings_file is not None and Path(settings_file).is_file():
        shutil.copyfile(settings_file, tmp / SETTINGS_FILE)
    if directory.exists():
        old = directory.with_name(directory.name + ".old")
        os.replace(directory, old)
        os.replace(tmp, directory)
        shutil.rmtree(old)
    else:
        os.replace(tmp, directory)
    return directory


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The complete checkpoints under ``run_dir/checkpoints``, oldest first."""
    root = Path(run_dir) / "checkpoints"
    found = sorted(root.glob(f"{_PREFIX}*[0-9]")) if root.is_dir() else []
    return [c for c in found if (c / STATE_FILE).is_file()]


def prune_checkpoints(run_dir: str | os.PathLike, keep: int) -> None:
    """Keep the newest ``keep`` checkpoints of a run, and the replay buffer only in the newest one."""
    found = list_checkpoints(run_dir)
    for old in found[:-keep]:
        shutil.rmtree(old)
    for older in found[-keep:-1]:
        if (older / "buffer").exists():
            shutil.rmtree(older / "buffer")


@dataclass
class Checkpoint:
    """A checkpoint as read from disk.

    Attributes:
        directory: where it was read from.
        state: what the trainer saved (``torch.load(weights_only=True)``).
        buffer: the replay buffer content (``None`` when it was not kept: only the newest checkpoint keeps it).
        carrier: the in-flight step data.
        metrics_file: the metrics logged up to this checkpoint.
        settings: the run's recorded settings (``run.json``), or ``None`` if it has none.
    """

    directory: Path
    state: dict
    buffer: TensorDictBase | None
    carrier: TensorDictBase
    metrics_file: Path
    settings: dict | None


def _read_one(directory: Path) -> Checkpoint:
    def unreadable(what: str, exc: Exception) -> ValueError:
        return ValueError(f"checkpoint {str(directory)!r}: {what} cannot be read safely ({type(exc).__name__}: "
                          f"{str(exc).splitlines()[0] if str(exc) else ''})")

    try:
        state = torch.load(directory / STATE_FILE, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - unreadable or code-carrying pickles are refused alike
        raise unreadable(STATE_FILE, exc) from None
    if not isinstance(state, dict) or "counters" not in state:
        raise ValueError(f"checkpoint {str(directory)!r}: {STATE_FILE} is not a safe_marl training state")
    parts = {}
    for name in ("buffer", "carrier"):
        if not (directory / name).exists():
            parts[name] = None
            continue
        try:  # allow_pickle=False: a pickled non-tensor entry is refused, never unpickled
            parts[name] = TensorDict.load_memmap(directory / name, allow_pickle=False).clone()
        except Exception as exc:  # noqa: BLE001
            raise unreadable(f"{name}/", exc) from None
    if parts["carrier"] is None:
        raise ValueError(f"checkpoint {str(directory)!r} has no carrier/ (in-flight step data)")
    settings = None
    if (directory / SETTINGS_FILE).is_file():
        try:
            settings = json.loads((directory / SETTINGS_FILE).read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise unreadable(SETTINGS_FILE, exc) from None
    return Checkpoint(directory, state, parts["buffer"], parts["carrier"], directory / "metrics.jsonl", settings)


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint directory, or the newest readable checkpoint of a run directory.

    Given a run directory, an unreadable newest checkpoint is skipped with a warning and the next newer one is
    tried. Nothing read can run code: ``state.pt`` is loaded with ``weights_only=True``, the memory maps with
    ``allow_pickle=False`` and the settings are JSON.

    Raises:
        FileNotFoundError: ``path`` is neither a checkpoint nor a run directory with checkpoints.
        ValueError: the checkpoint (every checkpoint of the run) cannot be read safely.
    """
    path = Path(path)
    if (path / STATE_FILE).is_file():
        return _read_one(path)
    candidates = list_checkpoints(path) if path.is_dir() else []
    if not candidates:
        raise FileNotFoundError(
            f"resume={str(path)!r} is neither a checkpoint directory (with {STATE_FILE}) nor a run directory "
            f"with checkpoints/{_PREFIX}*"
        )
    errors = []
    for directory in reversed(candidates):
        try:
            checkpoint = _read_one(directory)
        except ValueError as exc:
            errors.append(str(exc))
            continue
        for message in errors:
            warnings.warn(f"{message}; falling back to {str(directory)!r}", stacklevel=2)
        return checkpoint
    raise ValueError(f"no readable checkpoint under {str(path)!r}: " + "; ".join(errors))


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """The directory of the checkpoint :func:`read_checkpoint` reads from ``path``."""
    return read_checkpoint(path).directory


def load_checkpoint(path: str | os.PathLike) -> tuple[dict, TensorDictBase | None, TensorDictBase, Path]:
    """Read a checkpoint (see :func:`read_checkpoint`): ``(state, buffer content or None, carrier, metrics file)``."""
    c = read_checkpoint(path)
    return c.state, c.buffer, c.carrier, c.metrics_file

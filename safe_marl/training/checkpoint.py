"""Atomic, self-describing training checkpoints: one directory per epoch, read without running any code.

``<dir>/state.pt`` holds networks, optimisers, the safety model, counters and RNG states (tensors and plain
containers only, read with ``weights_only=True``); ``<dir>/buffer`` (newest checkpoint only) and
``<dir>/carrier`` hold the replay buffer content and the collector's in-flight step as TensorDict memory maps
(read by this module from files opened read-only: tensors only, each file exactly its recorded shape and dtype);
``<dir>/metrics.jsonl`` the metrics logged so far and ``<dir>/run.json`` the run's recorded settings (JSON);
``<dir>/checksums.json`` the size and SHA-256 of every other file. The directory is written under a temporary
name and renamed, so a crash never leaves a half-written checkpoint; a file changed or cut short later (a bad
disk, a partial copy) fails its checksum, and the reader falls back to an older checkpoint instead of reading it.
A disk that fills or fails mid-write ends the write with :class:`~safe_marl.diskio.WriteFailed` (one line) and
no temporary left; one a killed process left is never read and goes on the next start
(:func:`remove_partial_checkpoints`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from safe_marl.diskio import guarded, remove_stale_tmp, require_space, tmp_path, write_text_atomic

STATE_FILE = "state.pt"
SETTINGS_FILE = "run.json"
SUMS_FILE = "checksums.json"
_PREFIX = "epoch_"
_META = "meta.json"
# The dtypes a checkpoint's memory maps may hold (the names TensorDict's meta.json gives them).
_DTYPES = {str(d): d for d in (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8,
                               torch.int16, torch.int32, torch.int64, torch.bool)}
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # the keys our memory maps hold: plain names, never a path
_SUMS_TMP = tmp_path(SUMS_FILE).name  # a rewrite of the checksums a killed process left: no file of the checkpoint


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_checksums(directory: Path) -> None:
    """``directory/checksums.json``: ``{relative path: [size, sha256]}`` of every file under ``directory``."""
    files = sorted(p for p in directory.rglob("*") if p.is_file() and p.name not in (SUMS_FILE, _SUMS_TMP))
    sums = {p.relative_to(directory).as_posix(): [p.stat().st_size, _sha256(p)] for p in files}
    write_text_atomic(directory / SUMS_FILE, json.dumps(sums, indent=1),
                      f"the checksums of checkpoint {directory.name}")


def _tensor_bytes(obj) -> int:
    """The bytes of the tensors in a state (nested dicts, lists and tuples): what ``torch.save`` of it needs."""
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def _memmap_sizes(td: TensorDictBase):
    """The files ``td.memmap`` writes, in bytes: each node's meta.json (a block at most) and each leaf's data."""
    yield 1
    for value in td.values():
        if isinstance(value, TensorDictBase):
            yield from _memmap_sizes(value)
        else:
            yield value.numel() * value.element_size()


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
    what = f"checkpoint {directory.name}"
    with guarded(what, directory, tmp, needed=_tensor_bytes(state)):
        tmp.mkdir(parents=True)
        torch.save(state, tmp / STATE_FILE)
        maps = {"buffer": buffer} if buffer is not None and buffer.numel() > 0 else {}
        maps["carrier"] = carrier
        # TensorDict writes through mmap, where a full disk is SIGBUS (the process dies), not an error: room first
        require_space(tmp, [n for td in maps.values() for n in _memmap_sizes(td)], what)
        for name, td in maps.items():
            td.memmap(tmp / name, num_threads=0)
        shutil.copyfile(metrics_file, tmp / "metrics.jsonl")
        if settings_file is not None and Path(settings_file).is_file():
            shutil.copyfile(settings_file, tmp / SETTINGS_FILE)
        write_checksums(tmp)
        if directory.exists():
            old = directory.with_name(directory.name + ".old")
            os.replace(directory, old)
            os.replace(tmp, directory)
            shutil.rmtree(old)
        else:
            os.replace(tmp, directory)
    return directory


def checkpoint_dirs(run_dir: str | os.PathLike) -> list[Path]:
    """Every checkpoint directory under ``run_dir/checkpoints`` (complete or not: not the ``.tmp`` of one being
    written), oldest first."""
    root = Path(run_dir) / "checkpoints"
    return sorted(c for c in root.glob(f"{_PREFIX}*[0-9]") if c.is_dir()) if root.is_dir() else []


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The complete checkpoints under ``run_dir/checkpoints``, oldest first."""
    return [c for c in checkpoint_dirs(run_dir) if (c / STATE_FILE).is_file()]


def remove_partial_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Remove what a killed checkpoint write left under ``run_dir/checkpoints`` (``epoch_003.tmp/``, a
    checkpoint's ``.checksums.json.tmp``), with a warning each; return what was removed."""
    removed = remove_stale_tmp(Path(run_dir) / "checkpoints", [f"{_PREFIX}*"])
    for directory in checkpoint_dirs(run_dir):
        removed += remove_stale_tmp(directory, [SUMS_FILE])
    return removed


def prune_checkpoints(run_dir: str | os.PathLike, keep: int) -> None:
    """Keep the newest ``keep`` checkpoints of a run, and the replay buffer only in the newest one."""
    found = list_checkpoints(run_dir)
    for old in found[:-keep]:
        shutil.rmtree(old)
    for older in found[-keep:-1]:
        if (older / "buffer").exists():
            shutil.rmtree(older / "buffer")
            if (older / SUMS_FILE).is_file():
                write_checksums(older)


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


def _check_sums(directory: Path) -> bool:
    """Check every file of a checkpoint against its ``checksums.json``; ``False`` if it has none (written before
    checksums were kept). A missing, extra, resized or changed file raises ValueError naming it."""
    if not (directory / SUMS_FILE).is_file():
        return False
    try:
        sums = json.loads((directory / SUMS_FILE).read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{SUMS_FILE} cannot be read ({type(exc).__name__})") from None
    if not isinstance(sums, dict) or not all(isinstance(v, list) and len(v) == 2 for v in sums.values()):
        raise ValueError(f"{SUMS_FILE} is not a list of file checksums")
    found = {p.relative_to(directory).as_posix(): p for p in directory.rglob("*")
             if p.is_file() and p.name not in (SUMS_FILE, _SUMS_TMP)}
    for name in sorted(set(sums) | set(found)):
        if name not in found:
            raise ValueError(f"{name} is missing")
        if name not in sums:
            raise ValueError(f"{name} is not one of the files it was written with")
        size, digest = sums[name]
        if found[name].stat().st_size != size:
            raise ValueError(f"{name} holds {found[name].stat().st_size} bytes, written with {size}")
        if _sha256(found[name]) != digest:
            raise ValueError(f"{name} differs from the file written (checksum)")
    return True


def _shape(value, what: str) -> list[int]:
    if not isinstance(value, list) or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0
                                              for n in value):
        raise ValueError(f"{what} has no valid shape ({value!r})")
    return value


def read_memmap(directory: str | os.PathLike) -> TensorDict:
    """A TensorDict saved by ``TensorDictBase.memmap``, read into memory from files opened read-only.

    Only tensor leaves and nested TensorDicts are read (anything else, a pickled entry included, is refused), and
    each leaf's file must hold exactly the bytes of its recorded shape and dtype: a short file is an error, never
    zeros (TensorDict's own loader maps a writable file and grows a short one to size).

    Raises:
        ValueError: the directory is not such a memory map, or a file does not fit its record.
    """
    directory = Path(directory)
    try:
        meta = json.loads((directory / _META).read_text())
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{_META} cannot be read ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or "TensorDict" not in str(meta.get("_type")):
        raise ValueError(f"{_META} does not describe a TensorDict")
    batch = _shape(meta.get("shape"), "the TensorDict")
    expected_files, leaves = {_META}, {}
    for key, entry in meta.items():
        if key in ("shape", "device", "_type"):
            continue
        if not _KEY.fullmatch(key) or not isinstance(entry, dict):
            raise ValueError(f"entry {key!r} is not a tensor")
        if entry == {"type": "TensorDict"}:
            leaves[key] = read_memmap(directory / key)
            expected_files.add(key)
            continue
        if set(entry) != {"device", "shape", "dtype", "is_nested"} or entry["is_nested"] is not False \
                or entry["dtype"] not in _DTYPES:
            raise ValueError(f"entry {key!r} is not a dense tensor of a known dtype ({entry.get('type') or entry})")
        shape, dtype = _shape(entry["shape"], f"entry {key!r}"), _DTYPES[entry["dtype"]]
        file, size = directory / f"{key}.memmap", math.prod(shape) * dtype.itemsize
        expected_files.add(file.name)
        if size == 0:  # TensorDict writes no file for an empty tensor
            leaves[key] = torch.empty(shape, dtype=dtype)
            continue
        actual = file.stat().st_size if file.is_file() else None
        if actual != size:
            raise ValueError(f"{file.name} holds {'no file' if actual is None else f'{actual} bytes'}; its recorded "
                             f"shape {shape} of {entry['dtype']} needs {size}")
        with open(file, "rb") as f:  # read-only: reading can never change the file
            leaves[key] = torch.frombuffer(bytearray(f.read()), dtype=dtype).reshape(shape)
    extra = sorted(p.name for p in directory.iterdir() if p.name not in expected_files)
    if extra:
        raise ValueError(f"{', '.join(extra)} not recorded in its {_META}")
    try:
        td = TensorDict(leaves, batch_size=batch)
    except RuntimeError as exc:
        raise ValueError(f"its tensors do not fit its batch shape {batch} ({str(exc).splitlines()[0]})") from None
    device = meta.get("device")
    if isinstance(device, str) and device.startswith("cuda") and torch.cuda.is_available():
        try:  # back where it was saved from (a GPU run's in-flight step), as TensorDict's loader does
            td = td.to(torch.device(device))
        except (RuntimeError, ValueError):
            pass  # a GPU this machine lacks: the caller copies the values onto its own device
    return td


def _read_one(directory: Path) -> Checkpoint:
    def unreadable(what: str, exc: Exception) -> ValueError:
        return ValueError(f"checkpoint {str(directory)!r}: {what} cannot be read safely ({type(exc).__name__}: "
                          f"{str(exc).splitlines()[0] if str(exc) else ''})")

    try:
        verified = _check_sums(directory)
    except ValueError as exc:
        raise ValueError(f"checkpoint {str(directory)!r} is corrupt: {exc}") from None
    if not (directory / STATE_FILE).is_file():
        raise ValueError(f"checkpoint {str(directory)!r} has no {STATE_FILE}")
    if not verified:
        warnings.warn(f"checkpoint {str(directory)!r} has no {SUMS_FILE} (written before checksums were kept): its "
                      "bytes cannot be verified", stacklevel=3)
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
        try:  # tensors only, from files opened read-only: a pickled entry is refused, never unpickled
            parts[name] = read_memmap(directory / name)
        except (OSError, ValueError) as exc:
            raise unreadable(f"{name}/", exc) from None
    if parts["carrier"] is None:
        raise ValueError(f"checkpoint {str(directory)!r} has no carrier/ (in-flight step data)")
    if not (directory / "metrics.jsonl").is_file():
        raise ValueError(f"checkpoint {str(directory)!r} has no metrics.jsonl")
    settings = None
    if (directory / SETTINGS_FILE).is_file():
        try:
            settings = json.loads((directory / SETTINGS_FILE).read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise unreadable(SETTINGS_FILE, exc) from None
        if not isinstance(settings, dict):
            raise ValueError(f"checkpoint {str(directory)!r}: {SETTINGS_FILE} is not a JSON object")
    return Checkpoint(directory, state, parts["buffer"], parts["carrier"], directory / "metrics.jsonl", settings)


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read a checkpoint directory, or the newest readable checkpoint of a run directory.

    Given a run directory, an unreadable newest checkpoint (a file missing, changed or cut short, or one that
    cannot be read safely) is skipped with a warning and the next older one is tried. Nothing read can run code
    or change a file: ``state.pt`` is loaded with ``weights_only=True``, the memory maps by :func:`read_memmap`
    from files opened read-only, and the settings are JSON.

    Raises:
        FileNotFoundError: ``path`` is neither a checkpoint nor a run directory with checkpoints.
        ValueError: the checkpoint (every checkpoint of the run) cannot be read safely.
    """
    path = Path(path)
    if (path / STATE_FILE).is_file() or (path / SUMS_FILE).is_file():  # a checkpoint (one that lost state.pt too)
        return _read_one(path)
    candidates = checkpoint_dirs(path) if path.is_dir() else []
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

"""Writes that a full or failing disk cannot tear, and that say so in one line.

Every file the program writes goes through here: written under a temporary name next to it and renamed over it
(:func:`atomic_file`, :func:`write_text_atomic`), or appended whole lines at a time (:class:`LineFile`). A write
that meets ``ENOSPC``, ``EDQUOT`` or ``EIO`` removes its temporary file (or cuts the appended line back off) and
raises :class:`WriteFailed`, one line::

    could not write checkpoint epoch_003 to '/runs/x/checkpoints/epoch_003': no space left on device (212 KiB free)

The file it was replacing is never touched, so the last good state stays as it was. A temporary file that a
killed process could not remove is removed on the next start by :func:`remove_stale_tmp`, with a warning, and
is never read: every reader lists final names only.

torch's zip writer (``torch.save`` to a path) reports a short write as ``RuntimeError: [enforce fail at
inline_container.cc] unexpected pos ...`` with no errno. :func:`guarded` recognises that message, removes the
partial file and then decides by the free space: less than the write needed (``needed``, or any amount when the
caller gave none) is a full disk; more means the disk took less than it had room for (reported as such, with
torch's words).

Memory-mapped writes (TensorDict's ``memmap``) cannot report a full disk at all: a page that finds no room
kills the process with ``SIGBUS``. :func:`require_space` checks the free space for them first.
"""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import shutil
import traceback
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from fnmatch import fnmatch
from pathlib import Path

TMP = ".tmp"
DISK_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EIO})
# what torch's zip writer says when a write came up short (the C++ file of the writer, its class, its check)
_TORCH_SHORT_WRITE = re.compile(r"inline_container|PytorchStreamWriter|file write failed")


class WriteFailed(OSError):
    """A write the disk refused (full, over quota, failing): one line naming what, where and the free space
    (made by :func:`refused`).

    Attributes:
        errno: ``ENOSPC``, ``EDQUOT`` or ``EIO``.
        reason: the refusal in words (``no space left on device``).
        needed: the bytes the write needed, where known.
    """

    def __init__(self, message: str, code: int = errno.EIO, reason: str | None = None, needed: int | None = None):
        super().__init__(message)
        self.errno, self.reason, self.needed = code, reason or _strerror(code), needed

    def __reduce__(self):
        return type(self), (str(self), self.errno, self.reason, self.needed)


def refused(what: str, path: str | os.PathLike, code: int, reason: str | None = None,
            needed: int | None = None) -> WriteFailed:
    """``could not write <what> to '<path>': <reason> (<free> free[, <needed> needed])``."""
    reason = reason or _strerror(code)
    free = free_bytes(path)
    space = "free space unknown" if free is None else f"{human_bytes(free)} free"
    if needed is not None:
        space += f", {human_bytes(needed)} needed"
    return WriteFailed(f"could not write {what} to {str(path)!r}: {reason} ({space})", code, reason, needed)


def _strerror(code: int) -> str:
    text = os.strerror(code)
    return text[:1].lower() + text[1:]


def human_bytes(n: int) -> str:
    """``n`` bytes for people: ``512 B``, ``212 KiB``, ``2.9 MiB``, ``41 GiB``."""
    if n < 1024:
        return f"{int(n)} B"
    for unit in ("KiB", "MiB", "GiB", "TiB"):
        n /= 1024
        if n < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if n < 10 else f"{n:.0f} {unit}"


def _existing(path: Path) -> Path:
    path = Path(path).absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def free_bytes(path: str | os.PathLike) -> int | None:
    """The bytes free to this user on the filesystem of ``path`` (its nearest existing ancestor); ``None`` if
    the filesystem cannot say (a failing disk)."""
    try:
        return shutil.disk_usage(_existing(Path(path))).free
    except OSError:
        return None


def _remove(path: Path) -> None:
    """Remove a file or folder, as well as it can: what stays behind, the next start removes."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        elif path.exists() or path.is_symlink():
            path.unlink()
    except OSError:
        pass


def _disk_error(exc: BaseException, path: Path, needed: int | None) -> tuple[int, str | None] | None:
    """``(errno, reason)`` if ``exc`` is the disk refusing a write, else ``None``."""
    if isinstance(exc, WriteFailed):
        return exc.errno, exc.reason
    if isinstance(exc, OSError) and exc.errno in DISK_ERRORS:
        return exc.errno, None
    if isinstance(exc, RuntimeError) and _TORCH_SHORT_WRITE.search(str(exc)):
        free = free_bytes(path)  # with the partial file gone (guarded removed it and closed torch's writer)
        if free is None or needed is None or free < needed:
            return errno.ENOSPC, None
        words = str(exc).splitlines()[0].strip()
        return errno.EIO, f"the disk took less than it had room for (torch: {words})"
    return None


def _release(exc: BaseException) -> None:
    """Drop what the failed write's finished frames hold: torch's zip writer keeps its file open (and the space
    it took, unlinked or not) for as long as the traceback references it."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        traceback.clear_frames(exc.__traceback__)
        exc = exc.__context__


@contextmanager
def guarded(what: str, path: str | os.PathLike, tmp: str | os.PathLike | None = None,
            needed: int | None = None) -> Iterator[None]:
    """Run a write of ``what`` to ``path``; if it fails in any way, remove ``tmp`` (a file or a folder), and
    if the disk refused it, raise :class:`WriteFailed` (an inner one is named again after this ``what``).

    Args:
        needed: the bytes the write needs, where known (it decides what torch's errno-less short write was).
    """
    try:
        yield
    except BaseException as exc:
        _release(exc)
        if tmp is not None:
            _remove(Path(tmp))
        refusal = _disk_error(exc, Path(path), needed)
        if refusal is None:
            raise
        raise refused(what, path, *refusal, needed=getattr(exc, "needed", None) or needed) from exc


def tmp_path(path: str | os.PathLike, unique: bool = False) -> Path:
    """The temporary name a write of ``path`` goes to: ``.<name>.tmp``, or ``.<name>.<pid>.<random>.tmp`` where
    several processes may write ``path`` at once."""
    path = Path(path)
    tag = f".{os.getpid()}.{secrets.token_hex(4)}" if unique else ""
    return path.with_name(f".{path.name}{tag}{TMP}")


@contextmanager
def atomic_file(path: str | os.PathLike, what: str, tmp: str | os.PathLike | None = None, unique: bool = False,
                needed: int | None = None) -> Iterator[Path]:
    """``with atomic_file(path, "the report page") as tmp:`` write ``tmp`` (a file, or a folder); it is renamed
    over ``path`` when the block ends, or removed if the block fails (:func:`guarded`).

    Args:
        tmp: the temporary name; default :func:`tmp_path`.
    """
    path = Path(path)
    tmp = Path(tmp) if tmp is not None else tmp_path(path, unique)
    with guarded(what, path, tmp, needed):
        yield tmp
        os.replace(tmp, path)


def write_text_atomic(path: str | os.PathLike, text: str, what: str, unique: bool = False) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; a refused write raises :class:`WriteFailed`."""
    with atomic_file(path, what, unique=unique) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json_atomic(path: str | os.PathLike, obj, what: str, indent: int | None = 2, unique: bool = False) -> Path:
    """Write ``obj`` as JSON (``json.dumps(obj, indent=indent)``) to ``path`` atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=indent), what, unique=unique)


def copy_atomic(source: str | os.PathLike, path: str | os.PathLike, what: str,
                tmp: str | os.PathLike | None = None) -> Path:
    """Copy ``source`` to ``path`` atomically."""
    with atomic_file(path, what, tmp=tmp) as partial:
        shutil.copyfile(source, partial)
    return Path(path)


def save_figure(fig, path: str | os.PathLike, what: str = "a figure", **kwargs) -> Path:
    """``fig.savefig(path, **kwargs)`` (a matplotlib figure) atomically, in the format its suffix names."""
    path = Path(path)
    with atomic_file(path, what) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or None, **kwargs)
    return path


def require_space(path: str | os.PathLike, sizes: Iterable[int], what: str, where: str | os.PathLike | None = None
                  ) -> None:
    """Refuse, before writing, files of ``sizes`` bytes under ``path`` that its filesystem has no room for
    (each rounded up to whole blocks): for memory-mapped writes, which a full disk kills with ``SIGBUS``.

    Args:
        where: the path the message names (default ``path``).
    """
    try:
        block = os.statvfs(_existing(Path(path))).f_frsize or 4096
    except OSError:
        return  # no answer: the write itself meets the disk
    needed = sum(-(-int(size) // block) * block for size in sizes)
    free = free_bytes(path)
    if free is not None and free < needed:
        raise refused(what, where or path, errno.ENOSPC, needed=needed)


class LineFile:
    """A file that grows by whole lines (``metrics.jsonl``): a write the disk refuses is cut back off, so no torn
    line is ever left, and raises :class:`WriteFailed`. Written unbuffered: each :meth:`write` is on disk when it
    returns.

    Args:
        path: the file.
        what: what it holds, for the message (``the metrics``).
        append: keep what the file holds (else start it empty).
    """

    def __init__(self, path: str | os.PathLike, what: str, append: bool = True):
        self.path, self.what = Path(path), what
        with guarded(what, self.path):
            self._file = open(self.path, "ab" if append else "wb", buffering=0)  # noqa: SIM115 - closed in close()

    def write(self, text: str) -> None:
        data = memoryview(text.encode("utf-8"))
        start = os.fstat(self._file.fileno()).st_size
        try:
            while data:  # an unbuffered write may take part of it: the rest goes on
                data = data[self._file.write(data):]
        except BaseException:
            try:
                os.ftruncate(self._file.fileno(), start)
            except OSError:
                pass  # the disk refuses even that: the message below still says what failed
            with guarded(self.what, self.path):
                raise

    def close(self) -> None:
        self._file.close()


def _made_by_a_write_of(name: str, patterns: Iterable[str]) -> bool:
    stem = name.removesuffix(TMP).removeprefix(".")
    return any(fnmatch(stem, p) or fnmatch(stem, f"{p}.*") for p in patterns)


def remove_stale_tmp(folder: str | os.PathLike, patterns: Iterable[str], recursive: bool = False) -> list[Path]:
    """Remove the temporary files (and folders) that writes of the files named by ``patterns`` left in
    ``folder`` when a process was killed mid-write (``.run.json.tmp``, ``epoch_003.tmp/``), each with a warning.

    Args:
        patterns: glob patterns of the final names (``run.json``, ``epoch_*``, ``*.png``); a temporary name is
            ``<name>.tmp``, ``.<name>.tmp`` or ``.<name>.<tag>.tmp``.
        recursive: look in ``folder``'s subfolders too.

    Returns:
        What was removed.
    """
    folder, patterns = Path(folder), tuple(patterns)
    if not folder.is_dir():
        return []
    found = folder.rglob(f"*{TMP}") if recursive else folder.glob(f"*{TMP}")
    removed = []
    for path in sorted(found):
        if _made_by_a_write_of(path.name, patterns) and not any(p in removed for p in path.parents):
            _remove(path)
            removed.append(path)
            warnings.warn(f"removed a partial write left by an earlier run: {path}", stacklevel=2)
    return removed

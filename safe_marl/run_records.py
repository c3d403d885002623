"""Finished runs carried between machines: one small file per run, committed, restored where the run is missing.

A study of hours outlives the machine it started on: ``multirun/`` stays behind when a later session gets
another machine. The report pages read only a run's own files (``run.json``, ``metrics.jsonl``, ...), so a
finished run is kept whole by those files and its completion record, without its checkpoints (tens of MB of
replay buffer that nothing reads once the run is done)::

    records/<study>/<run name>.json.xz     # lzma-compressed JSON, about 40 KB for a 300k-transition run

    {"format": "safe_marl-run-record/1", "key": "<study>__<run name>",
     "done": {"fingerprint": "b70723aa93e6", ...},              # the completion record, as reproduce wrote it
     "versions": {"torch": "2.13.0+cpu", "numpy": "2.4.6", ...}, # what the fingerprint was measured with
     "files": {"metrics.jsonl": {"text": "..."}, "safety_model.pt": {"base64": "..."}, ...}}

:func:`save` writes one for every complete run given; :func:`restore` puts a record back where its run is not
complete, only while the record's fingerprint is the study's behaviour today (a stale record is left unread).
Reading a record never runs code: it is JSON, its file names are checked (relative, no ``..``, nothing under
``checkpoints/``) and its sizes are capped. Every record is read and checked before any run is written, so a bad
file writes nothing.
"""

from __future__ import annotations

import base64
import json
import lzma
import shutil
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from safe_marl.diskio import atomic_file, guarded
from safe_marl.reproduction import RunSpec, done_file, run_dir, state, write_done

FORMAT = "safe_marl-run-record/1"
SUFFIX = ".json.xz"
SKIPPED = "checkpoints"  # what a finished run no longer needs: its resume state
MAX_BYTES = 256 * 2**20  # a record's decompressed size, at most (a 300k-transition run's is about 0.4 MB)


def record_file(dest: Path, run: RunSpec) -> Path:
    """Where ``run``'s record lives under ``dest``: ``<dest>/<study>/<run name>.json.xz``."""
    return dest / run.study / f"{run.name}{SUFFIX}"


def _files(folder: Path) -> dict[str, dict[str, str]]:
    """Every regular file of a run folder but its checkpoints, as text where it is UTF-8, else base64."""
    files = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if rel.parts[0] == SKIPPED or not path.is_file() or path.is_symlink():
            continue
        data = path.read_bytes()
        try:
            files[rel.as_posix()] = {"text": data.decode("utf-8")}
        except UnicodeDecodeError:
            files[rel.as_posix()] = {"base64": base64.b64encode(data).decode("ascii")}
    return files


def pack(root: Path, run: RunSpec, versions: dict[str, str] | None = None) -> bytes:
    """The record of a complete run under ``root`` (its completion record and its files), compressed.

    ``versions``: the package versions its study's fingerprint was measured with (the fingerprint includes
    them), kept so that a stale record can say which differ on another machine.

    The same files give the same bytes (sorted keys, a fixed lzma preset), so saving twice changes nothing.

    Raises:
        ValueError: the run is not complete under ``root``.
    """
    done = state(root, run).record
    if done is None:
        raise ValueError(f"run {run.key} is not complete under {str(root)!r}: nothing to save")
    record = {"format": FORMAT, "key": run.key, "done": done, "files": _files(run_dir(root, run)),
              "versions": dict(versions or {})}
    return lzma.compress(json.dumps(record, sort_keys=True).encode("utf-8"), preset=6)


def save(root: Path, runs: list[RunSpec], dest: Path, versions: dict[str, dict[str, str]] | None = None
         ) -> tuple[int, int]:
    """Write the record of every complete run of ``runs`` to ``dest`` where it is absent or differs.

    ``versions``: per study, the package versions of its fingerprint (see :func:`pack`).

    Returns:
        ``(written, unchanged)``: how many records were written, and how many were already there as they are.
    """
    written = unchanged = 0
    for run in runs:
        if state(root, run).status != "complete":
            continue
        data, path = pack(root, run, (versions or {}).get(run.study)), record_file(dest, run)
        if path.is_file() and path.read_bytes() == data:
            unchanged += 1
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(path, f"the record of run {run.key}") as tmp:
            tmp.write_bytes(data)
        written += 1
    return written, unchanged


@dataclass(frozen=True)
class Record:
    """A record read and checked: its run's key, completion record and files (name -> bytes)."""

    key: str
    done: dict
    files: dict[str, bytes]
    versions: dict[str, str]

    @property
    def fingerprint(self) -> str:
        return self.done["fingerprint"]


def _bad(path: Path, why: str) -> ValueError:
    return ValueError(f"run record {str(path)!r}: {why}")


def _safe_name(name: object) -> bool:
    if not isinstance(name, str) or not name or "\\" in name or "\x00" in name:
        return False
    parts = PurePosixPath(name).parts
    return not PurePosixPath(name).is_absolute() and all(p not in ("", ".", "..") for p in parts) \
        and parts[0] != SKIPPED


def load(path: Path) -> Record:
    """Read and check one record (JSON only: nothing in it is run).

    Raises:
        ValueError: one line naming the file and what is wrong with it (not lzma, not JSON, too large, another
            format, a file name outside the run folder, a file neither text nor base64).
    """
    decompressor = lzma.LZMADecompressor()
    try:
        with open(path, "rb") as f:
            raw = decompressor.decompress(f.read(MAX_BYTES), max_length=MAX_BYTES + 1)
    except lzma.LZMAError as exc:
        raise _bad(path, f"not an lzma (.xz) file ({exc})") from None
    if len(raw) > MAX_BYTES or not decompressor.eof:
        raise _bad(path, f"larger than {MAX_BYTES // 2**20} MiB once decompressed, or cut short")
    try:
        record = json.loads(raw)
    except ValueError as exc:
        raise _bad(path, f"not JSON ({exc})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        found = record.get("format") if isinstance(record, dict) else type(record).__name__
        raise _bad(path, f"format {found!r}; allowed: {FORMAT!r}")
    key, done, files = record.get("key"), record.get("done"), record.get("files")
    versions = record.get("versions", {})
    if not isinstance(key, str) or not isinstance(done, dict) or not isinstance(done.get("fingerprint"), str) \
            or not isinstance(files, dict):
        raise _bad(path, "needs a string 'key', a 'done' object with a string 'fingerprint', and a 'files' object")
    if not isinstance(versions, dict) or not all(isinstance(v, str) for v in versions.values()):
        raise _bad(path, "'versions' must map package names to version strings")
    contents = {}
    for name, body in files.items():
        if not _safe_name(name):
            raise _bad(path, f"file name {name!r} is not a relative path inside the run folder (no '..', "
                       f"nothing under {SKIPPED}/)")
        if isinstance(body, dict) and set(body) == {"text"} and isinstance(body["text"], str):
            contents[name] = body["text"].encode("utf-8")
        elif isinstance(body, dict) and set(body) == {"base64"} and isinstance(body["base64"], str):
            try:
                contents[name] = base64.b64decode(body["base64"], validate=True)
            except ValueError:
                raise _bad(path, f"file {name!r}: not valid base64") from None
        else:
            raise _bad(path, f"file {name!r}: needs exactly one of 'text' or 'base64' (a string)")
    return Record(key, done, contents, versions)


def restore(dest: Path, root: Path, runs: list[RunSpec], prints: dict[str, str],
            versions: dict[str, dict[str, str]] | None = None) -> tuple[int, list[str]]:
    """Put back, under ``root``, every run of ``runs`` that is not complete there and has a valid record.

    A record counts while its fingerprint is its study's today (``prints``: study -> fingerprint); a stale
    record is left out with a line, which names the package versions that differ from today's (``versions``:
    per study) where the record kept its own. A run's folder that exists (a partial run) is replaced by the record's,
    and its completion record is written last, so a kill midway leaves a run that is simply started again.

    Returns:
        ``(restored, notes)``: how many runs were put back, and one line for each record left out.

    Raises:
        ValueError: a record that cannot be read, or one whose key is not its file's run; raised before any
            run is written.
    """
    todo, notes = [], []
    for run in runs:
        path = record_file(dest, run)
        if not path.is_file() or state(root, run, prints[run.study]).status == "complete":
            continue
        record = load(path)
        if record.key != run.key:
            raise _bad(path, f"holds run {record.key!r}, but its name is that of run {run.key!r}")
        if record.fingerprint != prints[run.study]:
            here = (versions or {}).get(run.study, {})
            differ = [f"{name} {old} there, {here.get(name, 'absent')} here" for name, old in
                      sorted(record.versions.items()) if here and here.get(name) != old]
            why = f"; versions differ: {', '.join(differ)}" if differ else ""
            notes.append(f"{path}: stale (made under fingerprint {record.fingerprint}, the study behaves as "
                         f"{prints[run.study]} today{why}): left out, the run will be made")
            continue
        todo.append((run, record))
    for run, record in todo:
        folder = run_dir(root, run)
        fresh = root / ".restore" / run.key  # outside the study's folder, where no report looks for runs
        shutil.rmtree(fresh, ignore_errors=True)
        try:
            for name, data in record.files.items():
                target = fresh / name
                target.parent.mkdir(parents=True, exist_ok=True)
                with guarded(f"file {name} of run {run.key}", target):
                    target.write_bytes(data)
        except BaseException:
            shutil.rmtree(fresh, ignore_errors=True)
            raise
        done_file(root, run).unlink(missing_ok=True)
        folder.parent.mkdir(parents=True, exist_ok=True)
        if folder.exists():
            shutil.rmtree(folder)
        fresh.rename(folder)
        write_done(root, run, record.done)
    return len(todo), notes

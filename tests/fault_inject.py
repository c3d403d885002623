"""Run a script with one write failing as a full disk fails it: ``python tests/fault_inject.py SCRIPT ARGS...``.

The fault comes from ``FAULT=<point>:<n>`` in the environment: the ``n``-th write at ``<point>`` (1-based) takes
part of its bytes, then raises ``OSError(ENOSPC)``, or torch's errno-less short write where torch writes. The
points are the calls that put bytes on disk, patched at the call the program makes:

- ``text:<name>``: ``Path.write_text`` of a temporary file whose name starts ``.<name>`` (the atomic text writes:
  run.json, timing.json, checksums.json, report pages, the reproduction's records);
- ``torch:<name>``: ``torch.save`` to a file named ``<name>`` (a checkpoint's state.pt) or ``.<name>...``
  (safety_model.pt), as ``RuntimeError: [enforce fail at inline_container.cc:672]`` with the disk's free space
  reported below what the write needs;
- ``lines:<name>``: the ``n``-th write of a :class:`safe_marl.diskio.LineFile` on ``<name>`` (metrics.jsonl);
- ``copy:<part>``: ``shutil.copyfile`` to a path containing ``<part>`` (a checkpoint's copy of the metrics);
- ``figure:<suffix>``: matplotlib's ``Figure.savefig`` to a temporary file ending ``<suffix>.tmp`` (a report's
  figures);
- ``space:<part>``: the free space of a path containing ``<part>`` is reported as 4 KiB (what a memory-mapped write
  is checked against before it starts: a full disk would kill it with SIGBUS).

Only ``n``-th matching call fails; the others run as usual.
"""

from __future__ import annotations

import errno
import os
import pathlib
import runpy
import shutil
import sys

import torch

import safe_marl.diskio as diskio

KIND, _, REST = os.environ.get("FAULT", "").partition(":")
NAME, _, NTH = REST.rpartition(":")
NTH = int(NTH or 1)
SEEN = [0]


def _fires() -> bool:
    SEEN[0] += 1
    return SEEN[0] == NTH


def _full(path) -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def install() -> None:
    if KIND == "text":
        original = pathlib.Path.write_text

        def write_text(self, data, *args, **kwargs):
            if self.name.startswith(f".{NAME}") and self.name.endswith(".tmp") and _fires():
                original(self, data[: len(data) // 2], *args, **kwargs)
                raise _full(self)
            return original(self, data, *args, **kwargs)

        pathlib.Path.write_text = write_text
    elif KIND == "torch":
        original_save = torch.save

        def save(obj, f, *args, **kwargs):
            name = os.path.basename(str(f))
            if isinstance(f, (str, os.PathLike)) and (name == NAME or name.startswith(f".{NAME}")) and _fires():
                with open(f, "wb") as partial:
                    partial.write(b"PK\x03\x04" + b"\0" * 1000)
                diskio.free_bytes = lambda path: 4096  # what a full disk reports once the partial file is gone
                raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 521472 vs 521364")
            return original_save(obj, f, *args, **kwargs)

        torch.save = save
    elif KIND == "lines":
        original_init = diskio.LineFile.__init__

        def init(self, path, what, append=True):
            original_init(self, path, what, append)
            if pathlib.Path(path).name == NAME:
                raw = self._file

                class Failing:
                    def write(self, data):
                        if _fires():
                            raw.write(bytes(data[: len(data) // 2]))
                            raise _full(path)
                        return raw.write(data)

                    def fileno(self):
                        return raw.fileno()

                    def close(self):
                        raw.close()

                self._file = Failing()

        diskio.LineFile.__init__ = init
    elif KIND == "copy":
        original_copy = shutil.copyfile

        def copyfile(src, dst, *args, **kwargs):
            if NAME in str(dst) and _fires():
                with open(src, "rb") as f, open(dst, "wb") as out:
                    out.write(f.read()[:100])
                raise _full(dst)
            return original_copy(src, dst, *args, **kwargs)

        shutil.copyfile = copyfile
    elif KIND == "figure":
        import matplotlib.figure

        original_savefig = matplotlib.figure.Figure.savefig

        def savefig(self, fname, *args, **kwargs):
            if str(fname).endswith(f"{NAME}.tmp") and _fires():
                with open(fname, "wb") as partial:
                    partial.write(b"\x89PNG")
                raise _full(fname)
            return original_savefig(self, fname, *args, **kwargs)

        matplotlib.figure.Figure.savefig = savefig
    elif KIND == "space":
        original_free = diskio.free_bytes

        def free_bytes(path):
            return 4096 if NAME in str(path) else original_free(path)

        diskio.free_bytes = free_bytes
    elif KIND:
        raise SystemExit(f"fault_inject: unknown FAULT kind {KIND!r}")


if __name__ == "__main__":
    install()
    script = sys.argv[1]
    sys.argv = sys.argv[1:]
    sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
    runpy.run_path(script, run_name="__main__")

"""Progress bars that suit where the output goes: a live tqdm bar on a terminal, plain lines in a log file.

tqdm redraws its bar with carriage returns; in a log file (a batch job, ``> train.log``, a pipe) those redraws
pile up into one line of hundreds of updates. Off a terminal, :func:`progress_bar` writes one plain line at most
every :data:`LOG_SECONDS` instead.
"""

from __future__ import annotations

import io
import sys

from tqdm.auto import tqdm as auto_tqdm
from tqdm.std import tqdm as std_tqdm

LOG_SECONDS = 30.0  # off a terminal: the least time between two progress lines
PLAIN_FORMAT = "{desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"


class _Lines(io.TextIOBase):
    """A text stream that turns tqdm's carriage-return redraws into whole lines (blank redraws dropped)."""

    def __init__(self, stream):
        super().__init__()
        self.stream = stream

    def write(self, text: str) -> int:
        line = text.replace("\r", "").strip()
        if line:
            self.stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def _interactive(stream) -> bool:
    """A terminal, or a notebook (whose streams are no tty but which draws tqdm's widget)."""
    if "ipykernel" in sys.modules:
        return True
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no stream, or a closed one
        return False


def progress_bar(iterable=None, *, enabled: bool = True, **kwargs) -> std_tqdm:
    """A tqdm bar over ``iterable`` on stderr: the usual bar on a terminal, one plain line every
    :data:`LOG_SECONDS` elsewhere, nothing when not ``enabled``.

    Args:
        iterable: what the bar iterates over, or ``None`` for a bar moved by ``update``.
        enabled: show the bar at all (``progress=false`` turns it off).
        kwargs: tqdm's arguments (``total``, ``initial``, ``desc``, ``unit``, ``leave``, ...).
    """
    stream = sys.stderr
    if not enabled or stream is None:
        return std_tqdm(iterable, disable=True, **kwargs)
    if _interactive(stream):
        return auto_tqdm(iterable, **kwargs)
    # a log cannot erase a line: every bar leaves its last one (leave=False would end the log on its 0% line)
    kwargs = {k: v for k, v in kwargs.items() if k not in ("mininterval", "dynamic_ncols", "ncols", "leave")}
    return std_tqdm(iterable, file=_Lines(stream), mininterval=LOG_SECONDS, bar_format=PLAIN_FORMAT, ascii=True,
                    leave=True, **kwargs)

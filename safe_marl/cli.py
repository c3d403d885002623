"""Helpers for the command-line entry points: user mistakes become one-line errors, not tracebacks."""

from __future__ import annotations

import functools
import json
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from omegaconf import OmegaConf

from safe_marl.training.records import setting_name

T = TypeVar("T")

# Errors that mean "the input was wrong": config values, files, actions.
USER_ERRORS = (ValueError, FileNotFoundError, PermissionError, KeyError)


def _root_cause(exc: BaseException) -> BaseException:
    """Unwrap Hydra's InstantiationException (and other chained wrappers) down to the user's error."""
    while exc.__cause__ is not None and not isinstance(exc, USER_ERRORS):
        exc = exc.__cause__
    return exc


def user_errors_exit(fn: Callable[..., T]) -> Callable[..., T]:
    """Run ``fn``; a ValueError-like error (possibly wrapped by Hydra) prints ``error: ...`` and exits 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # noqa: BLE001 - filtered below
            cause = _root_cause(exc)
            if not isinstance(cause, USER_ERRORS):
                raise
            message = cause.args[0] if isinstance(cause, KeyError) and cause.args else cause
            print(f"error: {message}", file=sys.stderr)
            sys.exit(2)

    return wrapper


def check_output_dirs(argv: list[str], default: str = ".") -> None:
    """Exit with a one-line error if an output directory given on the command line cannot be created.

    Hydra creates ``hydra.run.dir`` / ``hydra.sweep.dir`` before the task starts, and reports a failure there
    with a traceback; checking the nearest existing ancestor first keeps the error to one line.
    """
    targets = [a.split("=", 1)[1] for a in argv if a.split("=", 1)[0] in ("hydra.run.dir", "hydra.sweep.dir")]
    for target in targets or [default]:
        path = Path(target).absolute()
        ancestor = path
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if not ancestor.is_dir() or not os.access(ancestor, os.W_OK | os.X_OK):
            print(f"error: output directory {str(path)!r} cannot be created ({str(ancestor)!r} is not a writable "
                  "directory); set hydra.run.dir=PATH", file=sys.stderr)
            sys.exit(2)


def with_recorded_overrides(argv: list[str]) -> list[str]:
    """``argv`` with, on ``resume=PATH``, the resumed run's own command-line overrides in front (from its
    ``run.json``), so that ``resume=PATH`` alone continues the run as it was started; the user's overrides come
    after them and win (and must still match the checkpoint). The resumed job is a single run even if the run
    came from a sweep (``hydra.mode=RUN``)."""
    resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    if not resume or resume[-1] in ("", "null") or {"-m", "--multirun"} & set(argv):
        return argv
    path = Path(resume[-1]) / "run.json"  # a run directory and each of its checkpoints hold one
    try:
        recorded = json.loads(path.read_text()).get("overrides", [])
    except (OSError, ValueError, AttributeError):
        return argv  # the training script reports a missing or unreadable checkpoint
    own = [o for o in recorded if isinstance(o, str)
           and not o.split("=", 1)[0].lstrip("+~").startswith(("resume", "hydra"))]
    return [*own, "hydra.mode=RUN", *argv]


def register_resolvers() -> None:
    """The config's resolvers (``conf/config.yaml``): ``safe_marl.setting`` names a safety setting after its preset
    plus the solver/iterations that differ from it, ``safe_marl.zpad`` zero-pads sweep job numbers so that the
    folders sort in job order. Registered on import: a joblib worker imports this module with the task."""
    if not OmegaConf.has_resolver("safe_marl.setting"):
        OmegaConf.register_new_resolver("safe_marl.setting", setting_name)
    if not OmegaConf.has_resolver("safe_marl.zpad"):
        OmegaConf.register_new_resolver("safe_marl.zpad", lambda n, width=3: f"{int(n):0{int(width)}d}")


def one_line_warnings() -> None:
    """Show warnings as ``warning: message`` on stderr, without the source line."""
    warnings.formatwarning = lambda message, category, *args, **kwargs: f"warning: {message}\n"


register_resolvers()

"""Helpers for the command-line entry points: user mistakes become one-line errors, not tracebacks."""

from __future__ import annotations

import functools
import json
import os
import re
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

from omegaconf import OmegaConf

from safe_marl.diskio import WriteFailed
from safe_marl.structured_configs import register_configs
from safe_marl.training.records import algo_name, protocol_suffix, setting_name

T = TypeVar("T")

# Errors that mean "the input was wrong": config values, files, actions; and a write the disk refused (full or
# failing), which names what it was writing, where, and the space left.
USER_ERRORS = (ValueError, FileNotFoundError, PermissionError, KeyError, WriteFailed)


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


# A recorded override's key: an optional group add (``+``) or forced set (``++``), then names joined by ``.``/``/``.
_OVERRIDE_KEY = re.compile(r"(\+{0,2})([A-Za-z][A-Za-z0-9_]*(?:[./][A-Za-z][A-Za-z0-9_]*)*)")
# A string setting taken back: names, numbers, paths without spaces. Never an interpolation, a quote or a brace.
_PLAIN_STRING = re.compile(r"[A-Za-z0-9_.:/@%+-]*")
_ABSENT = object()


def _recorded_run(path: Path) -> dict | None:
    """The resumed run's ``run.json``: the run directory's (or checkpoint's) own, else its newest checkpoint's
    (with a warning); ``None`` if none can be read (the training script then reports the checkpoint)."""
    candidates = [path / "run.json"]
    if (path / "checkpoints").is_dir():
        candidates += sorted((path / "checkpoints").glob("epoch_*[0-9]/run.json"), reverse=True)
    for i, candidate in enumerate(candidates):
        try:
            recorded = json.loads(candidate.read_text())
        except (OSError, ValueError, UnicodeDecodeError):
            continue
        if isinstance(recorded, dict):
            if i > 0:
                print(f"warning: {str(candidates[0])!r} cannot be read; the run's settings come from "
                      f"{str(candidate)!r}", file=sys.stderr)
            return recorded
    return None


def _hydra_literal(value, key: str) -> str:
    """``value`` (a JSON scalar or list) written in Hydra's override grammar, re-serialised from its type."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)  # 0.001, 1e-05, inf, -inf, nan: each parses back to the same float
    if isinstance(value, str):
        if not _PLAIN_STRING.fullmatch(value):
            raise ValueError(f"its value {value[:40]!r} is not a plain name, number or path")
        return f"'{value}'"  # quoted: 'true', '1' or 'null' stay strings
    if isinstance(value, list):
        return "[" + ",".join(_hydra_literal(v, key) for v in value) + "]"
    raise ValueError(f"its recorded value is a {type(value).__name__}, not a setting's value")


def _lookup(config: dict, key: str):
    node = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return _ABSENT
        node = node[part]
    return node


@functools.lru_cache(maxsize=8)
def _compose(conf_dir: str, groups: tuple[str, ...]):
    """The config ``conf_dir`` composes with these group choices (read only: shared between calls)."""
    from hydra import compose, initialize_config_dir

    register_configs()  # conf/ starts from the library's schemas
    with initialize_config_dir(config_dir=conf_dir, version_base="1.3"):
        return compose(config_name="config", overrides=list(groups))


def recorded_overrides(recorded: dict, conf_dir: Path, where: str = "run.json", search: Sequence[Path] = ()
                       ) -> list[str]:
    """The command-line overrides a run was started with, rebuilt from its ``run.json`` as settings, not strings.

    Each recorded override is taken back only as one of two things, and anything else is refused:

    - a config group choice (``safety=rsgsm``, ``protocol/reward=code``, ``+experiment=thesis_two``): the group must
      be a folder of ``conf_dir`` (or of a ``search`` folder: the config folders of the user's own, which the
      command line names in ``hydra.searchpath``) and the choice one of its files; the name passed on is the file's;
    - a setting of the composed config (``train.epochs=1``): its value comes from the run's recorded resolved
      ``config`` (JSON), must be a scalar or a list of them, of a kind the setting holds (never a whole node), and
      is written out again from its type.

    Hydra flags (``--experimental-rerun``, ``-m``), ``hydra.*``, keys that name how an object is built
    (``_target_``), additions (``+key=``) and deletions (``~key``) of settings, interpolations (``${...}``) and
    nested nodes (``{...}``) are refused. ``resume`` itself is dropped (a resumed run records the one it came from).

    Raises:
        ValueError: one line naming the refused override.
    """
    from hydra.errors import HydraException
    from omegaconf import DictConfig, ListConfig

    overrides, config = recorded.get("overrides", []), recorded.get("config")
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise ValueError(f"{where}: 'overrides' is not a list of strings")
    groups, settings = [], []
    for override in overrides:
        key = override.split("=", 1)[0]
        match = _OVERRIDE_KEY.fullmatch(key)
        refuse = lambda why: ValueError(f"{where}: override {key[:60]!r} {why}; refused")  # noqa: B023
        if match is None or "=" not in override:
            raise refuse("is not a config setting or group (a Hydra flag, a deletion or a built object's key)")
        plus, name = match.groups()
        if name == "resume" or name.startswith("resume."):
            continue
        if name == "hydra" or name.startswith(("hydra.", "hydra/")):
            raise refuse("is a Hydra setting, never taken from a file")
        folders = [d / name for d in (conf_dir, *search) if (d / name).is_dir()]
        if folders:  # a config group
            options = {p.stem: p.stem for folder in folders for p in folder.glob("*.yaml")}
            choice = override.split("=", 1)[1]
            if plus == "++" or choice not in options:
                raise refuse(f"chooses {choice[:40]!r}; allowed: {', '.join(sorted(options))}")
            groups.append(f"{plus}{name}={options[choice]}")
            continue
        if plus == "+" or "/" in name:
            raise refuse("adds a setting or group that the config does not have")
        if not isinstance(config, dict):
            raise refuse("has no recorded value (run.json has no 'config')")
        value = _lookup(config, name)
        if value is _ABSENT:
            raise refuse("is not one of the run's recorded settings")
        try:
            settings.append((name, value, f"{name}={_hydra_literal(value, name)}"))
        except ValueError as exc:
            raise refuse(str(exc)) from None
    if settings:  # each setting must exist in the config the recorded groups compose, as a value (not a node)
        try:
            # the command line's own search path (never the file's) finds the user's groups
            path = [f"hydra.searchpath=[{','.join(f'file://{d.absolute()}' for d in search)}]"] if search else []
            schema = _compose(str(conf_dir.absolute()), (*groups, *path))
        except HydraException as exc:
            raise ValueError(f"{where}: its config groups {' '.join(groups)} do not compose "
                             f"({str(exc).splitlines()[0]})") from None
        for name, value, _ in settings:
            node = OmegaConf.select(schema, name, default=_ABSENT, throw_on_resolution_failure=False)
            if node is _ABSENT:
                raise ValueError(f"{where}: override {name!r} is not a setting of this config; refused")
            if isinstance(node, DictConfig) or (isinstance(node, ListConfig) and not isinstance(value, list)) \
                    or (isinstance(value, list) and node is not None and not isinstance(node, ListConfig)):
                raise ValueError(f"{where}: override {name!r} holds a {type(value).__name__}, where the config has "
                                 f"{'a node' if isinstance(node, DictConfig) else type(node).__name__}; refused")
    return [*groups, *(text for _, _, text in settings)]


def search_folders(argv: Sequence[str]) -> list[Path]:
    """The config folders a command line adds with ``hydra.searchpath=[file://DIR, ...]`` (its own words, never a
    file's)."""
    found = []
    for arg in argv:
        if arg.lstrip("+").startswith("hydra.searchpath="):
            found += [Path(p) for p in re.findall(r"file://([^,\]\s'\"]+)", arg)]
    return found


def with_recorded_overrides(argv: list[str], conf_dir: str | os.PathLike) -> list[str]:
    """``argv`` with, on ``resume=PATH``, the resumed run's own overrides in front, so that ``resume=PATH`` alone
    continues the run as it was started; the user's overrides come after them and win (and must still match the
    checkpoint). The recorded overrides are rebuilt by :func:`recorded_overrides`: config group choices from the
    ``conf_dir`` listing and settings from their recorded typed values; nothing the file says reaches Hydra's
    command line as it is written there. The resumed job is a single run even if the run came from a sweep
    (``hydra.mode=RUN``).

    Raises:
        ValueError: a recorded override that is not a setting or a group choice (one line naming it).
    """
    resume = [a.split("=", 1)[1] for a in argv if a.startswith("resume=")]
    if not resume or resume[-1] in ("", "null") or {"-m", "--multirun"} & set(argv):
        return argv
    recorded = _recorded_run(Path(resume[-1]))
    if recorded is None:
        return argv  # the training script reports a missing or unreadable checkpoint
    own = recorded_overrides(recorded, Path(conf_dir), where=f"resume={resume[-1]}: run.json",
                             search=search_folders(argv))
    # a group the command line adds again (``+baseline=x``, as a sweep's resumed run repeats its own command)
    # would appear twice in Hydra's defaults list, which it refuses: the command line's choice wins
    given = {a.split("=", 1)[0].lstrip("+") for a in argv if "=" in a}
    own = [o for o in own if not (o.startswith("+") and o.split("=", 1)[0].lstrip("+") in given)]
    return [*own, "hydra.mode=RUN", *argv]


def register_resolvers() -> None:
    """The config's resolvers (``conf/config.yaml``): ``safe_marl.setting`` names a safety setting after its preset
    plus the solver/iterations that differ from it, ``safe_marl.algo`` an algo preset plus a Lagrangian learner's
    cost limit, ``safe_marl.protocol`` is ``__<variant>`` for a protocol other
    than plain ``text`` (``__code``, ``__code-reward_text``) and empty for ``text``, ``safe_marl.zpad`` zero-pads
    sweep job numbers so that the folders sort in job order. Registered on import: a joblib worker imports this
    module with the task."""
    if not OmegaConf.has_resolver("safe_marl.setting"):
        OmegaConf.register_new_resolver("safe_marl.setting", setting_name)
    if not OmegaConf.has_resolver("safe_marl.algo"):
        OmegaConf.register_new_resolver("safe_marl.algo", algo_name)
    if not OmegaConf.has_resolver("safe_marl.protocol"):
        OmegaConf.register_new_resolver("safe_marl.protocol", protocol_suffix)
    if not OmegaConf.has_resolver("safe_marl.zpad"):
        OmegaConf.register_new_resolver("safe_marl.zpad", lambda n, width=3: f"{int(n):0{int(width)}d}")


def one_line_warnings() -> None:
    """Show warnings as ``warning: message`` on stderr, without the source line."""
    warnings.formatwarning = lambda message, category, *args, **kwargs: f"warning: {message}\n"


register_resolvers()

"""Command-line overrides composed as Hydra will compose them, with every composition error as one line.

Hydra reports a bad override (an unknown key, a config group option that has no file, a grammar error) over
several lines with exit status 1, and accepts two kinds it cannot use here: an added setting (``+algo.nope=3``)
reaches a settings class that has no such field, and a deleted one (``~train``) leaves a run without its section.
:func:`compose_overrides` composes first and turns each of these into a ``ValueError`` whose one line names the
override and what is allowed, so the entry points report them like every other user error.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from safe_marl.structured_configs import register_configs

# Hydra's wording for a key that the config does not have
_CANNOT_OVERRIDE = re.compile(r"Could not override '([^']+)'")
# Hydra flags that are not overrides (--help, --cfg, -cp ...) stay Hydra's to handle
_MULTIRUN_FLAGS = ("-m", "--multirun")
_MISSING = object()


def _groups(conf_dir: Path) -> list[str]:
    """Every config group: a folder of ``conf_dir`` that holds ``.yaml`` options, as ``safety/pretrain``."""
    return sorted({str(p.parent.relative_to(conf_dir)) for p in conf_dir.rglob("*.yaml") if p.parent != conf_dir})


def _keys(cfg: DictConfig, parent: str) -> list[str]:
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if not isinstance(node, DictConfig):
        return []
    return sorted(str(k) for k in node if not str(k).startswith("_") and not (not parent and k == "hydra"))


def _unknown(key: str, cfg: DictConfig | None, conf_dir: Path, how: str = "") -> ValueError:
    """The one-line error for ``key``, which is neither a setting of ``cfg`` nor a config group."""
    if "/" in key:
        return ValueError(f"unknown config group {key!r}{how}; allowed: {', '.join(_groups(conf_dir))}")
    parent = key.rpartition(".")[0]
    allowed = _keys(cfg, parent) if cfg is not None else []
    where = f" in {parent!r}" if parent else ""
    listed = f"; allowed{where}: {', '.join(allowed)}" if allowed else ""
    return ValueError(f"unknown setting {key!r}{how}{listed}")


def _one_line(exc: BaseException) -> str:
    """Hydra's message (and its OmegaConf cause) on one line, without the config search path it appends."""
    text = str(exc) + ("\n" + str(exc.__cause__) if exc.__cause__ is not None else "")
    lines = []
    for line in text.splitlines():
        if line.strip().startswith("Config search path"):
            break
        if line.strip() and not line.strip().startswith(("full_key:", "object_type=", "See https://")):
            lines.append(line.strip().rstrip(".:"))
    return "; ".join(dict.fromkeys(lines))


def compose_overrides(overrides: list[str], conf_dir: str | os.PathLike, config_name: str = "config",
                      multirun: bool = False) -> DictConfig:
    """The task config (without its ``hydra`` node) that ``overrides`` compose from ``conf_dir``.

    Args:
        overrides: the command line's overrides (no flags).
        conf_dir: the config folder of the entry point.
        config_name: its primary config.
        multirun: compose as ``-m`` does: sweeps (``seed=0,1``) are left to the sweeper, every other override is
            checked.

    Raises:
        ValueError: one line naming the override and what is allowed: an unparsable override, an unknown key or
            config group, a group option that has no file, an added (``+key=``, ``++key=``) setting the config
            does not have, a deleted (``~key``) setting or group.
    """
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException, MissingConfigException, OverrideParseException
    from hydra.types import RunMode
    from omegaconf.errors import OmegaConfBaseException

    conf_dir = Path(conf_dir).absolute()
    register_configs()  # conf/ starts from the library's schemas (the values a file does not set come from them)
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except OverrideParseException as exc:
        raise ValueError(f"cannot parse override {exc.override!r}: {_one_line(exc)}") from None

    def compose(lines: list[str]) -> DictConfig:
        with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
            return GlobalHydra.instance().hydra.compose_config(
                config_name, lines, run_mode=RunMode.MULTIRUN if multirun else RunMode.RUN)

    added = []  # settings (not groups) added with + or ++: checked against the config composed without them
    for override in parsed:
        if override.is_hydra_override():
            continue
        key = override.key_or_group
        is_group = (conf_dir / key).is_dir()
        if override.is_delete():
            what = "config group" if is_group else "setting"
            raise ValueError(f"override {override.input_line!r} deletes the {what} {key!r}, which a run needs; "
                             "set its value instead")
        if (override.is_add() or override.is_force_add()) and not is_group:
            added.append(override)
    try:
        cfg = compose(overrides)
        if added:
            base = compose([o.input_line for o in parsed if o not in added])
            for override in added:
                if OmegaConf.select(base, override.key_or_group, default=_MISSING) is _MISSING:
                    raise _unknown(override.key_or_group, base, conf_dir, f" (added by {override.input_line!r})")
    except MissingConfigException as exc:
        options = f"; allowed: {', '.join(exc.options)}" if exc.options else ""
        raise ValueError(f"{str(exc).splitlines()[0]}{options}") from None
    except (HydraException, OmegaConfBaseException) as exc:
        match = _CANNOT_OVERRIDE.search(str(exc))
        if match is None:
            raise ValueError(_one_line(exc)) from None
        key = match.group(1)
        try:  # name what the config holds there
            rest = compose([o.input_line for o in parsed if o.key_or_group != key])
        except (HydraException, OmegaConfBaseException):
            rest = None
        raise _unknown(key, rest, conf_dir) from None
    with open_dict(cfg):
        del cfg["hydra"]
    try:  # an interpolation the user wrote (train.epochs=${nope}) resolves here or nowhere
        OmegaConf.to_container(cfg, resolve=True)
    except OmegaConfBaseException as exc:
        where = getattr(exc, "full_key", None) or "the config"
        raise ValueError(f"cannot resolve {where}: {_one_line(exc)}") from None
    return cfg


def check_overrides(argv: list[str], conf_dir: str | os.PathLike, config_name: str = "config") -> None:
    """:func:`compose_overrides` on a command line; a command with Hydra flags other than ``-m`` is left to Hydra.

    Raises:
        ValueError: as :func:`compose_overrides`.
    """
    flags = [a for a in argv if a.startswith("-")]
    if set(flags) - set(_MULTIRUN_FLAGS):
        return
    compose_overrides([a for a in argv if a not in _MULTIRUN_FLAGS], conf_dir, config_name,
                      multirun=bool(flags))

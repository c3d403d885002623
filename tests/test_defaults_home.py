"""One home per default: the library's classes and functions hold every default, conf/ only what a preset changes.

``safe_marl.structured_configs`` registers a schema per settings object, generated from the library. These tests
hold every place that could grow a second copy of a default to the library: the schemas, every YAML file under
conf/, every composed config, and README.md's tables. The library's defaults are read here from the classes and
signatures themselves, not through the module under test.
"""

import dataclasses
import importlib.util
import inspect
import re
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.utils import get_object
from omegaconf import OmegaConf

from safe_marl.algorithms import DDPGSettings, TD3Settings
from safe_marl.envs import ArenaParams, ReachEnv
from safe_marl.safety import PretrainSettings, build_safety_layer
from safe_marl.structured_configs import GROUP, SCHEMAS
from safe_marl.training import TrainSettings

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
FILES = sorted(CONF.rglob("*.yaml"))


def _fields(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls)}


def _arguments(function, *skip) -> dict:
    return {name: p.default for name, p in inspect.signature(function).parameters.items()
            if name not in ("self", *skip) and p.kind is p.POSITIONAL_OR_KEYWORD}


# Where conf/ composes each settings object, and the library's defaults of its settings.
LIBRARY = {
    "algo": _fields(DDPGSettings),
    "train": _fields(TrainSettings),
    "safety.pretrain": _fields(PretrainSettings),
    "safety": _arguments(build_safety_layer, "env", "progress"),  # the two the training script passes
    "env": {**_fields(ArenaParams), **_arguments(ReachEnv.__init__)},  # ReachEnv takes the arena as **arena
}
# Settings that only a subclass's schema adds, composed at the same place by its preset (algo=td3).
EXTRA = {"td3": {k: v for k, v in _fields(TD3Settings).items() if k not in LIBRARY["algo"]}}
EXTRA_AT = {"td3": "algo"}
# Settings the config gives no default: each preset names its own (a preset without one fails to compose).
REQUIRED = {"safety.model"}
# Settings that hold another schema's node (its own entry above).
NODES = {"safety.pretrain"}


def _plain(value):
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def _same(a, b) -> bool:
    """Equal as a config holds them: ``0`` restates ``0.0``; ``1`` does not restate ``true``."""
    a, b = _plain(a), _plain(b)
    return isinstance(a, bool) == isinstance(b, bool) and a == b


def config_defaults() -> dict[str, object]:
    """``{"algo.gamma": 0.99, ...}``: every setting that has a config default, and that default."""
    places = [*LIBRARY.items(), *((EXTRA_AT[name], extra) for name, extra in EXTRA.items())]
    return {f"{at}.{name}": _plain(default) for at, defaults in places for name, default in defaults.items()
            if f"{at}.{name}" not in REQUIRED | NODES}


DEFAULTS = config_defaults()


# -------------------------------------------------------------------------------------------- the schemas
@pytest.mark.parametrize("schema", SCHEMAS, ids=lambda s: s.name)
def test_each_schema_is_its_library_object_s_settings_and_defaults(schema):
    stored = OmegaConf.to_container(ConfigStore.instance().load(f"{GROUP}/{schema.name}.yaml").node)
    settings = {k: v for k, v in stored.items() if not k.startswith("_")}
    assert set(settings) == set(LIBRARY[schema.at]) | set(EXTRA.get(schema.name, {}))
    for name, value in settings.items():
        key = f"{schema.at}.{name}"
        want = "???" if key in REQUIRED else None if key in NODES else DEFAULTS[key]
        assert _same(value, want), key
    if "_target_" in stored:
        assert get_object(stored["_target_"]) is schema.source


# -------------------------------------------------------------------------------------------- conf/'s files
def _defaults_entries(data) -> list:
    return list(data.get("defaults", [])) if isinstance(data, dict) else []


def _load(path: Path) -> dict:
    return yaml.safe_load(path.read_text()) or {}


def _header(path: Path) -> str | None:
    """The package a file's ``# @package`` header names (``_global_``: the root, ``""``), else ``None``."""
    header = re.search(r"^# @package (\S+)", path.read_text(), re.MULTILINE)
    return None if header is None else "" if header.group(1) == "_global_" else header.group(1)


def _package(path: Path) -> str:
    """Where a file's keys land: its ``# @package`` header, else its group (``safety/pretrain`` ->
    ``safety.pretrain``); a file outside a group lands where a file that includes it ``@_here_`` does."""
    if _header(path) is not None:
        return _header(path)
    relative = path.relative_to(CONF)
    if relative.parent != Path("."):
        return ".".join(relative.parent.parts)
    includers = {_package(p) for p in FILES if f"/{path.stem}@_here_" in map(str, _defaults_entries(_load(p)))}
    assert len(includers) <= 1, f"{relative} lands in several packages: {includers}"
    return includers.pop() if includers else ""  # not included: a primary config (config.yaml)


def _leaves(node, prefix: str):
    for key, value in node.items():
        if key in ("defaults", "hydra") or str(key).startswith("_"):
            continue
        full = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict):
            yield from _leaves(value, full)
        else:
            yield full, value


def _join(package: str, key: str) -> str:
    return f"{package}.{key}" if package else key


def _parents(path: Path, package: str) -> list[tuple[Path, str]]:
    """The files ``path``'s defaults list merges before its own values, with the package each lands at (the
    library schemas, ``/schema/...``, are not files: their values are the defaults)."""
    group = path.parent
    found = []
    for entry in _defaults_entries(_load(path)):
        if entry == "_self_":
            break
        if isinstance(entry, dict):
            (key, option), = entry.items()
            if key.startswith("override "):
                continue
            where, _, at = key.partition("@")
            folder = CONF / where.lstrip("/") if where.startswith("/") else group / where
            found.append((folder / f"{option}.yaml", _join(package, at or where.rsplit("/", 1)[-1])))
        else:
            where, _, at = str(entry).partition("@")
            if where.startswith(f"/{GROUP}/"):
                continue
            file = CONF / f"{where.lstrip('/')}.yaml" if where.startswith("/") else group / f"{where}.yaml"
            found.append((file, package if at in ("", "_here_") else _join(package, at)))
    return found


def _values(path: Path, package: str) -> dict[str, object]:
    """Every value ``path`` composes at ``package`` (or its header's): its parents', then its own."""
    package = package if _header(path) is None else _header(path)
    values = {}
    for parent, at in _parents(path, package):
        values.update(_values(parent, at))
    values.update(dict(_leaves(_load(path), package)))
    return values


def duplicates() -> list[str]:
    """``file: key = value`` for every value a file writes that equals its library default, where what it
    overrides is the default too: its parents' value, else the default command line's (a ``_global_`` preset such
    as ``protocol/learner/code.yaml`` overrides conf/env/reach.yaml's ``num_envs: 20``), else the default."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        base = dict(_leaves(OmegaConf.to_container(compose(config_name="config")), ""))
    found = []
    for path in FILES:
        package = _package(path)
        inherited = {}
        for parent, at in _parents(path, package):
            inherited.update(_values(parent, at))
        for key, value in _leaves(_load(path), package):
            overridden = inherited.get(key, base.get(key, value))
            if key in DEFAULTS and _same(value, DEFAULTS[key]) and _same(overridden, value):
                found.append(f"{path.relative_to(CONF)}: {key} = {value!r}")
    return found


def test_no_file_under_conf_restates_a_library_default():
    found = duplicates()
    assert not found, f"{len(found)} values restate the library's default (delete them):\n" + "\n".join(found)


def test_the_duplicate_finder_sees_a_restated_default(tmp_path, monkeypatch):
    """The check above can fail: a copy of conf/ with one restated default is caught, with its file and key."""
    import shutil

    copy = tmp_path / "conf"
    shutil.copytree(CONF, copy)
    with (copy / "algo" / "maddpg.yaml").open("a") as f:
        f.write("gamma: 0.99\n")
    with (copy / "protocol" / "learner" / "code.yaml").open("a") as f:
        f.write("train:\n  stagger: true\n")
    monkeypatch.setitem(globals(), "CONF", copy)
    monkeypatch.setitem(globals(), "FILES", sorted(copy.rglob("*.yaml")))
    assert duplicates() == ["algo/maddpg.yaml: algo.gamma = 0.99", "protocol/learner/code.yaml: train.stagger = True"]


# -------------------------------------------------------------------------------------------- compositions
def _written() -> dict[str, list]:
    """Every value some file under conf/ writes, by the key it lands at."""
    written: dict[str, list] = {}
    for path in FILES:
        for key, value in _leaves(_load(path), _package(path)):
            written.setdefault(key, []).append(value)
    return written


def _every_option() -> list[list[str]]:
    lines = [[]]
    for group in sorted({str(p.parent.relative_to(CONF)) for p in FILES if p.parent != CONF}):
        added = "+" if group.split("/")[0] in ("experiment", "baseline", "ablation") else ""
        lines += [[f"{added}{group}={p.stem}"] for p in sorted((CONF / group).glob("*.yaml"))]
    return lines


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("overrides", _every_option(), ids=lambda o: " ".join(o) or "defaults")
def test_every_composed_value_is_the_library_default_or_a_preset_s(overrides):
    composed = OmegaConf.to_container(compose_cfg(*overrides))
    written = _written()
    for key, default in DEFAULTS.items():
        node = composed
        for part in key.split(".")[:-1]:
            node = node.get(part, {})
        if key.rsplit(".", 1)[1] not in node:
            continue  # safety=none holds no layer settings
        value = node[key.rsplit(".", 1)[1]]
        assert _same(value, default) or any(_same(value, w) for w in written.get(key, [])), (
            f"{key} = {value!r} is neither the library's default {default!r} nor a value a file under conf/ sets")


def test_every_library_setting_is_a_setting_of_the_composed_config():
    """The command line (and safe_marl.overrides, which checks it against this config) knows every setting."""
    composed = OmegaConf.to_container(compose_cfg("safety=rsgsm"))
    for at, defaults in LIBRARY.items():
        node = composed
        for part in at.split("."):
            node = node[part]
        assert {k for k in node if not k.startswith("_")} == set(defaults), at


# -------------------------------------------------------------------------------------------- README.md
def test_the_readme_settings_tables_are_generated_from_the_library():
    spec = importlib.util.spec_from_file_location("settings_table_script", ROOT / "scripts" / "settings_table.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    text = (ROOT / "README.md").read_text()
    assert script.BEGIN in text and script.END in text, "README.md has no generated settings tables"
    assert script.readme_with_tables(text) == text, "README.md is stale: run python scripts/settings_table.py"
    tables = text[text.index(script.BEGIN):text.index(script.END)]
    rows = dict(re.findall(r"^\| `([\w.]+)` \| `([^`]*)`", tables, re.MULTILINE))
    assert {key for key in rows} == set(DEFAULTS)
    for key, value in rows.items():
        assert _same(yaml.safe_load(value), DEFAULTS[key]), key


def _table(text: str, header: str) -> list[list[str]]:
    lines = text[text.index(header):].splitlines()[2:]
    return [[cell.strip() for cell in line.strip("|").split(" | ")] for line in lines[:next(
        i for i, line in enumerate(lines) if not line.startswith("|"))]]


def _first_code(cell: str):
    return yaml.safe_load(re.search(r"`([^`]+)`", cell).group(1))


def test_the_readme_arena_switches_state_the_library_defaults_and_the_code_protocol():
    """README's DESIGN §6 table: the default column is ArenaParams's, the original-code column protocol=code's."""
    rows = _table((ROOT / "README.md").read_text(), "| row | switch | default (thesis text) | original code |")
    code = compose_cfg("protocol=code").env
    assert len(rows) == 8
    for _, switch, default, original in rows:
        name = _first_code(switch)
        assert _same(_first_code(default), DEFAULTS[f"env.{name}"]), name
        assert _same(_first_code(original), OmegaConf.to_container(code)[name]), name


def test_the_readme_protocol_families_state_what_protocol_code_sets():
    rows = _table((ROOT / "README.md").read_text(), "| family | rows | `code` sets |")
    assert {row[0].strip("`") for row in rows} == {p.name for p in (CONF / "protocol").iterdir() if p.is_dir()}
    for family, _, sets in rows:
        family = family.strip("`")
        assert re.search(r"[a-z_.]+=", sets), family
        cfg, text = compose_cfg(f"protocol/{family}=code", "safety=rsgsm"), compose_cfg("safety=rsgsm")
        for key, value in re.findall(r"([a-z_.]+)=(\S+?)(?=[ `])", sets):
            assert _same(OmegaConf.select(cfg, key), yaml.safe_load(value)), (family, key)
            assert not _same(OmegaConf.select(text, key), yaml.safe_load(value)), (family, key)

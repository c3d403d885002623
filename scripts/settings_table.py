"""The configuration reference's tables, generated from their one home: the library's defaults and docstrings.

    python scripts/settings_table.py            # rewrite the tables in docs/reference/configuration.md
    python scripts/settings_table.py --check    # exit 1 if that page differs from what this writes

The page gets, between its settings markers: the config groups (``conf/<group>/*.yaml``: the folder is the
registry) with their default choice; the top-level settings of ``conf/config.yaml`` with its comments; and one
table per schema of :mod:`safe_marl.structured_configs` (``algo``, ``train``, ``safety``, ``safety.pretrain``,
``env``): each setting, its library default (and the value conf/ gives it where that differs, as ``num_envs: 1``,
training 20), and the first sentence of its entry in the class's or function's ``Args:``.
``tests/test_defaults_home.py`` holds the page to this output and fails when a setting is missing from it.
"""

import argparse
import inspect
import json
import re
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from safe_marl.structured_configs import REQUIRED, SCHEMAS, config_default, library_defaults, register_configs

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "reference" / "configuration.md"
CONF = ROOT / "conf"
BEGIN, END = "<!-- settings-table: begin (python scripts/settings_table.py) -->", "<!-- settings-table: end -->"
# The composition the "in training" values come from: a safety layer, so that safety.* holds every setting.
COMMAND = ["safety=rsgsm"]


def documented(obj) -> dict[str, str]:
    """``{argument: its entry}`` of the ``Args:`` section of ``obj``'s docstring (``a, b: text`` gives both)."""
    doc = inspect.getdoc(obj.__init__ if inspect.isclass(obj) and not obj.__doc__ else obj) or ""
    lines = doc.split("Args:", 1)[1].splitlines()[1:] if "Args:" in doc else []
    entries, names, indent = {}, None, None
    for line in lines:
        if not line.strip():
            break
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        match = re.match(r"([\w, ]+): (.*)", line.strip())
        if depth == indent and match:
            names = [n.strip() for n in match.group(1).split(",")]
            for name in names:
                entries[name] = match.group(2)
        elif depth > indent and names:
            for name in names:
                entries[name] += " " + line.strip()
        elif depth < indent:
            break
    return entries


def sentence(text: str) -> str:
    """The first sentence of a docstring entry (outside parentheses; a bare ``row n.`` keeps the next one), in
    Markdown (``x`` -> `x`, :class:`~a.B` -> `B`)."""
    text = re.sub(r":\w+:`~?([\w.]+)`", lambda m: f"`{m.group(1).rsplit('.', 1)[-1]}`", text)
    text = text.replace("``", "`").replace("|", "\\|")
    depth, start = 0, 0
    for i, char in enumerate(text):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if char == "." and depth == 0 and text[i + 1:i + 2] in (" ", ""):
            if not re.fullmatch(r"row \d+", text[start:i]):
                return text[:i]
            start = i + 2
    return text.rstrip(".")


def literal(value) -> str:
    """A value as a config writes it."""
    if isinstance(value, str):
        return value
    return json.dumps(config_default(value))


def _parent(schema):
    """The schema at the same place whose class ``schema``'s extends (td3's is ddpg's), or ``None``."""
    return next((other for other in SCHEMAS if other is not schema and other.at == schema.at
                 and inspect.isclass(schema.source) and inspect.isclass(other.source)
                 and issubclass(schema.source, other.source)), None)


def _composed(overrides: list[str], hydra: bool = False) -> dict:
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides, return_hydra_config=hydra)
        return OmegaConf.to_container(cfg, resolve=False)


# Groups a user never picks: the library's schemas (structured configs the presets start from).
INTERNAL_GROUPS = ("schema",)


def groups_table() -> str:
    """One row per config group under conf/: its options (the files) and the choice the default command makes."""
    choices = _composed([], hydra=True)["hydra"]["runtime"]["choices"]
    groups = sorted({p.parent.relative_to(CONF).as_posix() for p in CONF.rglob("*.yaml") if p.parent != CONF})
    rows = ["| group | options | default |", "|---|---|---|"]
    for group in groups:
        if group.split("/")[0] in INTERNAL_GROUPS:
            continue
        options = ", ".join(sorted(p.stem for p in (CONF / group).glob("*.yaml")))
        default = f"`{choices[group]}`" if choices.get(group) else f"none: add one with `+{group}=NAME`"
        rows.append(f"| `{group}=` | {options} | {default} |")
    return "\n".join(rows)


def top_level_comments() -> dict[str, str]:
    """``{key: its comment}`` of conf/config.yaml's top-level settings (a comment may go on over the next lines)."""
    comments, key = {}, None
    for line in (CONF / "config.yaml").read_text().splitlines():
        setting = re.match(r"^(\w+):[^#]*#\s?(.*)$", line)
        if setting and setting.group(1) not in ("defaults", "hydra"):
            key = setting.group(1)
            comments[key] = setting.group(2).strip()
        elif key and re.match(r"^\s+#", line):
            comments[key] += " " + line.split("#", 1)[1].strip()
        else:
            key = None
    return comments


def top_level_table() -> str:
    """The top-level settings (``agents``, ``seed``, ...), their defaults and conf/config.yaml's comment on each."""
    composed, comments = _composed([]), top_level_comments()
    rows = ["| setting | default | |", "|---|---|---|"]
    for key, value in composed.items():
        if isinstance(value, dict):
            continue
        if key not in comments:
            raise ValueError(f"conf/config.yaml has no comment on the top-level setting {key!r}")
        text = comments[key].replace("|", "\\|")
        rows.append(f"| `{key}` | `{'null' if value is None else literal(value)}` | {text} |")
    return "\n".join(rows)


def tables() -> str:
    """The Markdown of the groups, the top-level settings and every schema's table (a subclass's lists only the
    settings it adds)."""
    register_configs()
    base = _composed(COMMAND)
    parts = ["Config groups (`group=option` on the command line; `conf/<group>/<option>.yaml`):\n\n" + groups_table(),
             "Top-level settings (`conf/config.yaml`):\n\n" + top_level_table()]
    for schema in sorted(SCHEMAS, key=lambda s: (s.at, _parent(s) is not None)):
        parent = _parent(schema)
        docs = {}
        for source in (schema.extra, schema.source):  # the source's own entries win
            if source is not None:
                docs.update(documented(source))
        node = _composed([*COMMAND, f"{schema.at}={schema.name}"]) if parent else base
        for key in schema.at.split("."):
            node = node[key]
        inherited = library_defaults(parent) if parent else {}
        rows = ["| setting | default | |", "|---|---|---|"]
        for name, (_, default) in library_defaults(schema).items():
            if name in inherited:
                continue
            if name not in docs:
                raise ValueError(f"{schema.source.__qualname__}'s docstring documents no {name!r} under Args:")
            value = f"`{literal(default)}`" if default is not REQUIRED else "each preset's"
            if isinstance(node[name], dict):  # a schema of its own (safety.pretrain): its table
                value = f"the `{schema.at}.{name}` table"
            elif default is not REQUIRED and node[name] != config_default(default):  # what conf/ sets
                value += f" (training: `{literal(node[name])}`)"
            rows.append(f"| `{schema.at}.{name}` | {value} | {sentence(docs[name])} |")
        where = f"`{schema.at}`" + (f" with `{schema.at}={schema.name}`, beside the settings above" if parent else "")
        parts.append(f"{where} ({_source_name(schema)}):\n\n" + "\n".join(rows))
    return "\n\n".join(parts)


def _source_name(schema) -> str:
    names = [f"`{s.__qualname__}`" for s in (schema.source, schema.extra) if s is not None]
    return " and ".join(names)


def page_with_tables(text: str) -> str:
    """``text`` (the configuration page) with the block between the markers replaced by :func:`tables`."""
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    return text[:start] + "\n" + tables() + "\n" + text[end:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help=f"exit 1 if {PAGE.relative_to(ROOT)} is not up to date")
    args = parser.parse_args()
    text = PAGE.read_text()
    new = page_with_tables(text)
    if args.check:
        if new != text:
            print(f"{PAGE.relative_to(ROOT)}'s settings tables differ from the library: run python "
                  "scripts/settings_table.py", file=sys.stderr)
            return 1
        return 0
    PAGE.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())

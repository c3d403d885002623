"""The README's tables of settings, generated from their one home: the library's defaults and docstrings.

    python scripts/settings_table.py            # rewrite the tables in README.md (between the settings markers)
    python scripts/settings_table.py --check    # exit 1 if README.md differs from what this writes

One table per schema of :mod:`safe_marl.structured_configs` (``algo``, ``train``, ``safety``, ``safety.pretrain``,
``env``): each setting, its library default (and the value conf/ gives it where that differs, as
``num_envs: 1``, training 20), and the first sentence of its entry in the class's or function's ``Args:``.
``tests/test_defaults_home.py`` holds README.md to this output.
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
README = ROOT / "README.md"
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


def _composed(overrides: list[str]) -> dict:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return OmegaConf.to_container(compose(config_name="config", overrides=overrides), resolve=False)


def tables() -> str:
    """The Markdown of every schema's table (a subclass's lists only the settings it adds)."""
    register_configs()
    base = _composed(COMMAND)
    parts = []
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


def readme_with_tables(text: str) -> str:
    """``text`` (README.md) with the block between the markers replaced by :func:`tables`."""
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    return text[:start] + "\n" + tables() + "\n" + text[end:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md is not up to date")
    args = parser.parse_args()
    text = README.read_text()
    new = readme_with_tables(text)
    if args.check:
        if new != text:
            print("README.md's settings tables differ from the library: run python scripts/settings_table.py",
                  file=sys.stderr)
            return 1
        return 0
    README.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())

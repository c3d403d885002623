"""Every code block of README.md and of every docs page (:data:`PAGES`: ``docs/**/*.md`` but the generated results
pages) runs as written (with tiny protocol overrides), so the docs cannot drift.

Convention (documented in the README and docs/getting_started.md): a block preceded by
``<!-- skip-test: reason -->`` is not run (installs, the test suite itself); one preceded by ``<!-- slow-test -->``
runs under ``-m slow``. ``python`` blocks are
executed; ``bash`` blocks run each command line, ``python scripts/X.py`` with :data:`TINY` appended and
``<placeholder>`` path parts replaced by the newest run folder there, in one scratch directory per block.
"""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
# Written by scripts (report.py, baselines_report.py, ...) from run folders: their one code block is the
# regenerate command of a full reproduction (tests/test_docs.py checks that they hold nothing else).
GENERATED = DOCS / "results"
PAGES = (README, *sorted(p for p in DOCS.rglob("*.md") if GENERATED not in p.parents))

# Appended to each script's command line: the same commands, a tiny protocol.
_TRAIN = ["train.epochs=1", "train.steps_per_epoch=40", "train.eval_steps=50", "train.eval_envs=2",
          "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
          "env.num_envs=2", "env.max_steps=25", "progress=false", "++safety.pretrain.epochs=1",
          "++safety.pretrain.steps_per_epoch=50", "++safety.pretrain.eval_steps=20"]
TINY = {"train.py": _TRAIN, "rollout.py": ["rollout.steps=50"], "render.py": ["--steps", "3", "--size", "32"],
        "report.py": [], "scaling_report.py": []}
# An experiment preset sweeps 5 seeds; two are enough to show the pipeline runs.
EXPERIMENT_SEEDS = "hydra.sweeper.params.seed='0,1'"


def blocks(text: str, page: str = "README.md") -> list[dict]:
    """The fenced code blocks of ``text`` (of ``page``): language, code, line number, and the marker comment before
    it. Blocks in ``text`` (shown output) are not code."""
    found, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if not m or not m.group(1):
            i += 1
            continue
        start, j = i, i + 1
        while not lines[j].startswith("```"):
            j += 1
        before = next((lines[k].strip() for k in range(start - 1, -1, -1) if lines[k].strip()), "")
        marker = re.match(r"<!--\s*(skip-test|slow-test)\b:?\s*(.*?)\s*-->", before)
        found.append({"page": page, "lang": m.group(1), "code": "\n".join(lines[start + 1:j]), "line": start + 1,
                      "marker": marker.group(1) if marker else None, "reason": marker.group(2) if marker else ""})
        i = j + 1
    return found


BLOCKS = blocks(README.read_text())
DOC_BLOCKS = [b for page in PAGES[1:] for b in blocks(page.read_text(), page.relative_to(ROOT).as_posix())
              if b["lang"] not in ("text", "yaml")]


def _param(block):
    marks = [pytest.mark.slow] if block["marker"] == "slow-test" else []
    if block["marker"] == "skip-test":
        marks.append(pytest.mark.skip(reason=f"{block['page']}: {block['reason']}"))
    page = "" if block["page"] == "README.md" else block["page"].replace("/", "-") + "-"
    return pytest.param(block, id=f"{page}{block['lang']}-line{block['line']}", marks=marks)


def _fill_placeholders(arg: str, cwd: Path) -> str:
    """``[key=]folder/<run>`` -> the newest folder under ``cwd/folder`` that holds a run (``run.json``)."""
    if "<" not in arg:
        return arg
    key, _, path = arg.rpartition("=")
    parent = cwd / path.split("<", 1)[0]
    runs = sorted((p.parent for p in parent.rglob("run.json") if "checkpoints" not in p.parts),
                  key=lambda p: p.stat().st_mtime)
    assert runs, f"no run under {parent} for {arg!r}"
    return f"{key}={runs[-1]}" if key else str(runs[-1])


def commands(code: str) -> list[list[str]]:
    """The command lines of a bash block, without comments and continuation breaks."""
    code = code.replace("\\\n", " ")
    return [shlex.split(line, comments=True) for line in code.splitlines() if shlex.split(line, comments=True)]


def run_command(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    assert argv[0] == "python" and len(argv) > 1, f"README command {shlex.join(argv)!r}: not a python command"
    script = Path(argv[1])
    assert script.parts[0] == "scripts" and script.name in TINY, f"no tiny overrides for {argv[1]!r}"
    args = [_fill_placeholders(a, cwd) for a in argv[2:]]
    extra = list(TINY[script.name])
    if any(a.startswith("+experiment=") for a in args):
        extra.append(EXPERIMENT_SEEDS)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WANDB_MODE": "disabled"}
    return subprocess.run([sys.executable, str(ROOT / script), *args, *extra], capture_output=True, text=True,
                          timeout=900, cwd=cwd, env=env)


def test_readme_blocks_are_found_and_marked_sparingly():
    langs = {b["lang"] for b in BLOCKS}
    assert {"bash", "python"} <= langs and langs <= {"bash", "python"}, langs
    skipped = [b for b in BLOCKS if b["marker"] == "skip-test"]
    assert all(b["reason"] for b in skipped)  # every skip says why
    assert len(skipped) <= len(BLOCKS) // 3


@pytest.mark.parametrize("block", [_param(b) for b in BLOCKS + DOC_BLOCKS if b["lang"] == "python"])
def test_python_block_runs(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(block["code"], f"{block['page']}:{block['line']}", "exec"), {"__name__": "__readme__"})


@pytest.mark.parametrize("block", [_param(b) for b in BLOCKS + DOC_BLOCKS if b["lang"] == "bash"])
def test_bash_block_runs(block, tmp_path):
    for argv in commands(block["code"]):
        out = run_command(argv, tmp_path)
        assert out.returncode == 0, f"{block['page']}:{block['line']}: {shlex.join(argv)}\n{out.stderr[-3000:]}"


def test_docs_pages_have_only_python_bash_and_shown_output_blocks():
    assert DOC_BLOCKS and {b["lang"] for b in DOC_BLOCKS} <= {"bash", "python"}


def test_the_own_env_config_shown_is_the_one_the_tests_run():
    page = DOCS / "howto" / "own_env.md"
    (shown,) = [b["code"] for b in blocks(page.read_text()) if b["lang"] == "yaml"]
    used = (ROOT / "tests" / "conf_toy" / "env" / "toy.yaml").read_text()
    assert shown.strip() == "\n".join(line for line in used.splitlines() if not line.startswith("#")).strip()


@pytest.mark.parametrize("module", ["safe_marl.contract", "safe_marl.envs.reach", "safe_marl.safety.build",
                                    "safe_marl.safety.transform", "safe_marl.run"])
def test_docstring_examples_run(module):
    """The examples in the docstrings the API reference shows: the contract's checker, the env, the layer builder
    (the joint layer), the env transform and the run entry point."""
    import doctest
    import importlib

    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 1 and result.failed == 0


def test_safety_table_lists_every_preset():
    """The safety layers page's table of presets has one row per ``conf/safety/*.yaml``, and nothing else; the
    README names the same presets."""
    presets = sorted(p.stem for p in (ROOT / "conf" / "safety").glob("*.yaml"))
    text = (DOCS / "concepts" / "safety_layers.md").read_text()
    table = text[text.index("| `safety=` |"):]
    rows = re.findall(r"^\| `([\w-]+)` \|", table.split("\n\n", 1)[0], flags=re.M)
    assert sorted(rows) == presets
    readme = README.read_text()
    named = readme[readme.index("`safety=` is one of"):].split("(", 1)[0]
    assert sorted(re.findall(r"`(\w+)`", named)) == presets


def test_readme_links_resolve_inside_the_repository():
    text = README.read_text()
    assert "../shared" not in text
    for link in re.findall(r"\]\(([^)#]+)\)", text):
        if not link.startswith("http"):
            assert (ROOT / link).exists(), link

"""The documentation site (mkdocs.yml, docs/) and the README as its front page.

``mkdocs build --strict`` (run by .ci/run) fails on a broken link, anchor or API reference; these tests hold what a
build does not see, and need no docs tooling: the README's size, the nav against the pages on disk, the generated
results pages holding no runnable code, CI running the README's test command and the strict build, the API pages
naming importable objects, the figure script, and Markdown that renders as it reads.
"""

import importlib
import importlib.util
import re
import shlex
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
MKDOCS = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
RESULTS = DOCS / "results"


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _excluded(page: str) -> bool:
    """Whether mkdocs.yml's ``exclude_docs`` (gitignore-style patterns) leaves ``page`` out of the site."""
    for pattern in MKDOCS["exclude_docs"].split():
        if pattern.endswith("/") and page.startswith(pattern):
            return True
        if Path(page).match(pattern) and ("/" not in pattern or page.count("/") == pattern.count("/")):
            return True
    return False


def _nav_pages(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, dict):
        return [p for value in node.values() for p in _nav_pages(value)]
    return [p for item in node for p in _nav_pages(item)]


NAV = _nav_pages(MKDOCS["nav"])
PENDING = _module(DOCS / "_hooks" / "pending_pages.py", "pending_pages").PENDING
PAGES = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
SITE_PAGES = [p for p in PAGES if not _excluded(p)]
OWN_PAGES = [p for p in SITE_PAGES if not p.startswith("results/")]  # written by hand, not by a script


# -------------------------------------------------------------------------------------------- the README
def test_the_readme_is_a_front_page():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200, f"README.md has {len(lines)} lines; move detail into docs/"


def test_the_readme_keeps_the_two_set_up_commands():
    text = README.read_text()
    assert "pip install torch==2.13.0 && pip install -e . && python scripts/train.py\n" in text
    assert 'pip install torch==2.13.0 && pip install -e ".[test]" && python -m pytest\n' in text


def test_ci_runs_the_readme_test_command_and_the_strict_docs_build():
    """.ci/run is the README's test command, step by step (pip through ``python -m``), then the docs build."""
    text = README.read_text()
    (command,) = re.findall(r"^(pip install torch\S* && .*\[test\].* && python -m pytest)$", text, re.MULTILINE)
    steps = [shlex.split(part) for part in command.split(" && ")]
    ci = [shlex.split(line) for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.startswith(("#", "set ", "cd ", "export ", "site=", "trap "))]
    expected = [["python", "-m", "pip", "install", "--quiet", *step[2:]] if step[0] == "pip" else step for step in steps]
    assert ci[:len(expected)] == expected, ci
    rest = ci[len(expected):]
    assert rest[0] == ["python", "-m", "pip", "install", "--quiet", "-e", ".[docs]"]
    assert rest[1][:5] == ["python", "-m", "mkdocs", "build", "--strict"]


def test_the_docs_extra_installs_the_site_builder():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = {re.split(r"[\[<>=]", requirement)[0] for requirement in extras["docs"]}
    assert {"mkdocs", "mkdocs-material", "mkdocstrings"} <= names
    plugins = [next(iter(p)) if isinstance(p, dict) else p for p in MKDOCS["plugins"]]
    assert MKDOCS["theme"]["name"] == "material" and "mkdocstrings" in plugins


# -------------------------------------------------------------------------------------------- the nav
def test_every_page_is_in_the_nav_and_every_nav_entry_is_a_page():
    assert sorted(set(NAV)) == sorted(NAV), "a page is twice in the nav"
    assert sorted(set(NAV) - set(PENDING)) == sorted(set(SITE_PAGES) - set(PENDING))
    for page in set(NAV) - set(SITE_PAGES):
        assert page in PENDING, f"the nav names {page}, which is neither in docs/ nor a pending generated page"


def test_a_pending_page_is_a_generated_one():
    """The hook stubs only pages that a script writes under docs/results/, never a hand-written one."""
    for page, script in PENDING.items():
        assert page.startswith("results/") and (ROOT / script).is_file(), (page, script)


@pytest.mark.parametrize("section", ["Getting started", "Concepts", "How-to", "Reference", "Results"])
def test_the_nav_has_each_section(section):
    assert any(isinstance(item, dict) and section in item for item in MKDOCS["nav"]), section


def test_the_nav_holds_every_page_the_issue_asked_for():
    wanted = ["getting_started.md", "env_contract.md", "concepts/safety_layers.md", "concepts/joint_projection.md",
              "concepts/learners.md", "howto/sweeps.md", "howto/loggers.md", "howto/resume.md", "howto/own_env.md",
              "torchrl_example.md", "vmas.md", "safety_transform.md", "reference/configuration.md",
              "reference/protocols.md", "reference/reproduction.md", "reference/benchmarks.md",
              "results/report.md", "results/baselines.md", "results/baselines_tuning.md",
              "results/baselines_v1/baselines.md", "results/scaling.md", "results/converged/report.md",
              "results/joint_two/report.md", "results/vmas.md"]
    assert not set(wanted) - set(NAV)


# -------------------------------------------------------------------------------------------- links
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


@pytest.mark.parametrize("page", OWN_PAGES)
def test_the_links_of_a_page_resolve(page):
    """Relative links (and images) of a hand-written page point at a file of the site, or at a pending page."""
    text = re.sub(r"```.*?```", "", (DOCS / page).read_text(), flags=re.S)
    for link in LINK.findall(text):
        if link.startswith(("http://", "https://", "#")):
            continue
        target = (DOCS / page).parent / link.split("#", 1)[0]
        relative = target.resolve().relative_to(DOCS.resolve()).as_posix() if DOCS.resolve() in target.resolve(
            ).parents else None
        assert relative is not None, f"{page}: {link} leaves docs/ (the site cannot serve it)"
        assert target.exists() or relative in PENDING, f"{page}: {link} is not a file"
        assert not _excluded(relative), f"{page}: {link} is excluded from the site"


# -------------------------------------------------------------------------------------------- generated pages
def test_the_results_pages_hold_no_runnable_code_but_their_regenerate_commands():
    """docs/results/ is written by scripts, so tests/test_readme.py leaves it out: its only blocks are the
    full-reproduction commands the report scripts paste in (hours of runs)."""
    blocks = _module(ROOT / "tests" / "test_readme.py", "readme_blocks").blocks
    for path in sorted(RESULTS.rglob("*.md")):
        for block in blocks(path.read_text(), path.relative_to(ROOT).as_posix()):
            assert block["lang"] in ("bash", "text"), (path, block["line"])
            if block["lang"] == "bash":
                assert all(line.startswith("python scripts/reproduce.py ") for line in block["code"].splitlines())


def test_the_results_pages_embed_figures_that_exist():
    for path in sorted(RESULTS.rglob("*.md")):
        for link in LINK.findall(path.read_text()):
            if not link.startswith("http"):
                assert (path.parent / link.split("#", 1)[0]).exists(), (path, link)


# -------------------------------------------------------------------------------------------- the API reference
IDENTIFIER = re.compile(r"^::: ([\w.]+)\s*$", re.MULTILINE)


def _resolve(identifier: str):
    parts = identifier.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for name in parts[cut:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(identifier)


API = sorted((DOCS / "reference" / "api").glob("*.md"))
DOCUMENTED = {identifier for page in API for identifier in IDENTIFIER.findall(page.read_text())}


@pytest.mark.parametrize("identifier", sorted(DOCUMENTED))
def test_each_api_entry_names_an_importable_object(identifier):
    _resolve(identifier)


def test_the_api_reference_covers_the_public_entry_points():
    members = {identifier for page in API for identifier in re.findall(r"^ +- (\w+)$", page.read_text(), re.M)}
    shown = {identifier.rsplit(".", 1)[-1] for identifier in DOCUMENTED} | members | DOCUMENTED
    wanted = {"ReachEnv", "check_safe_env", "SafeVmasEnv", "build_safety_layer", "SafetyLayer", "JointSafetyLayer",
              "SafetyTransform", "ConstraintModel", "pretrain_constraint_model", "safe_marl.contract", "safe_marl.run",
              "safe_marl.algorithms", "safe_marl.training", "DDPGAgents", "Trainer", "TrainSettings"}
    assert not wanted - shown, sorted(wanted - shown)


def test_the_api_reference_shows_each_shared_args_entry_once_per_name_and_roles_as_code():
    extension = _module(DOCS / "_hooks" / "griffe_split_names.py", "griffe_split_names")
    assert extension.plain_roles("see :class:`~a.b.Layer` and :func:`a.b.train`.") == "see `Layer` and `a.b.train`."
    split = extension.split_shared_entries
    doc = "Summary.\n\nArgs:\n    low, high: action bounds,\n        floats.\n    margin: m.\n\nReturns:\n    a, b: x.\n"
    assert split(doc) == ("Summary.\n\nArgs:\n    low: action bounds,\n        floats.\n    high: action bounds,\n"
                          "        floats.\n    margin: m.\n\nReturns:\n    a, b: x.")


# -------------------------------------------------------------------------------------------- figures
def test_the_correction_figure_is_drawn_by_the_library(tmp_path):
    script = _module(DOCS / "figures" / "draw_correction.py", "draw_correction")
    out = script.draw(tmp_path / "correction.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (DOCS / "figures" / "correction.png").exists()
    page = (DOCS / "concepts" / "safety_layers.md").read_text()
    assert "](../figures/correction.png)" in page
    closed, exact = script.corrections()
    # the page's example prints the same two actions
    assert f"tensor([{closed[0]:.4f}, {closed[1]:.4f}])" in page and f"tensor([{exact[0]:.4f}, {exact[1]:.4f}])" in page


# -------------------------------------------------------------------------------------------- Markdown
def markdown_problems(text: str) -> list[str]:
    """Lines where Python-Markdown would not start the table or list that the source shows: a table row or a list
    item right after a paragraph line, with no blank line between (GitHub renders both; MkDocs does not)."""
    problems, fenced, previous = [], False, ""
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
            previous = ""
            continue
        if fenced:
            continue
        starts_table = line.startswith("|") and not previous.startswith("|")
        starts_list = re.match(r"(- |\d+\. )", line) and not re.match(r"(\s*- |\s*\d+\. |\s+\S)", previous)
        if previous.strip() and not previous.startswith(("#", "<!--", "$$")) and (starts_table or starts_list):
            problems.append(f"{number}: {line[:60]}")
        previous = line
    return problems


@pytest.mark.parametrize("page", OWN_PAGES)
def test_tables_and_lists_start_after_a_blank_line(page):
    assert not markdown_problems((DOCS / page).read_text())


def test_the_markdown_check_sees_a_glued_table():
    assert markdown_problems("Text:\n| a | b |\n|---|---|\n\nText:\n- item\n") == ["2: | a | b |", "6: - item"]
    assert markdown_problems("Text:\n\n| a |\n|---|\n\n- item\n- item\n  more\n- item\n") == []


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-n0", "-q"]))

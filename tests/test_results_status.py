"""Pages that know their provenance: a report stamps the fingerprints of the studies it read, and
scripts/results_status.py says per page whether they are today's (exit 0 all current, 1 any stale, 2 bad input)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from safe_marl.report.provenance import INDEX_FILE, gather, regenerate_command, stamp, studies_under

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "results_status.py"


def _page(path: Path, command: str = "python scripts/report.py multirun/reproduce/full/a --out x") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"# A page\n\nRegenerate: `{command}`\n\n## Claims\n\nsome text\n")
    return path


def _status(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=900, env={"WANDB_MODE": "disabled", "PATH": "/usr/bin:/bin"})


def _results(tmp_path: Path) -> Path:
    """A tiny results tree: a current page, a stale one in a subfolder, one with no provenance, a notes file."""
    results = tmp_path / "results"
    stamp(_page(results / "report.md"), {"a": "aaaaaaaaaaaa", "b": "bbbbbbbbbbbb"}, "python scripts/report.py a b")
    stamp(_page(results / "sub" / "old.md"), {"a": "aaaaaaaaaaaa", "c": None}, "python scripts/report.py a c",
          note="made before runs were keyed by behaviour")
    _page(results / "lost.md")
    (results / "report_notes.md").write_text("notes are a page's input, not a page\n")
    return results


def _fingerprints(tmp_path: Path, given: dict) -> Path:
    path = tmp_path / "today.json"
    path.write_text(json.dumps(given))
    return path


def test_a_stamp_sits_under_the_regenerate_line_once_and_in_the_index_beside_the_page(tmp_path):
    page = _page(tmp_path / "p.md")
    stamp(page, {"a": "aaaaaaaaaaaa"}, "cmd one")
    stamp(page, {"a": "111111111111", "b": None}, "cmd two")  # a regenerated page replaces its stamp
    lines = page.read_text().splitlines()
    marks = [i for i, line in enumerate(lines) if line.startswith("<!-- provenance -->")]
    assert len(marks) == 1 and lines[marks[0] - 2].startswith("Regenerate:")
    assert "`a` 111111111111, `b` unknown" in lines[marks[0]]
    assert json.loads((tmp_path / INDEX_FILE).read_text()) == {
        "p.md": {"studies": {"a": "111111111111", "b": None}, "command": "cmd two"}}
    assert regenerate_command(page) == "python scripts/report.py multirun/reproduce/full/a --out x"
    assert studies_under("python scripts/report.py multirun/reproduce/66f9b4961bb9/thesis_two "
                         "../multirun/reproduce/66f9b4961bb9/joint_two/rsgsm__0 --out .", "66f9b4961bb9") \
        == ["thesis_two", "joint_two"]


def test_gather_reads_each_runs_fingerprint_and_calls_a_mixed_or_missing_one_unknown(tmp_path):
    def run(name, study, fingerprint=None):
        folder = tmp_path / "runs" / name
        folder.mkdir(parents=True)
        (folder / "run.json").write_text(json.dumps({"study": study}))
        if fingerprint:
            (folder / "fingerprint.json").write_text(json.dumps({"study": study, "fingerprint": fingerprint}))
        return folder

    run("a0", "a", "aaaaaaaaaaaa"), run("a1", "a", "aaaaaaaaaaaa")
    run("b0", "b", "bbbbbbbbbbbb"), run("b1", "b", "cccccccccccc")  # made by two behaviours: no one fingerprint
    single = run("c0", "c")  # a run made by hand: no fingerprint
    assert gather([tmp_path / "runs"]) == {"a": "aaaaaaaaaaaa", "b": None, "c": None}
    assert gather([single, tmp_path / "runs" / "a0"]) == {"a": "aaaaaaaaaaaa", "c": None}


def test_results_status_lists_every_page_with_its_state_and_exits_like_git_diff(tmp_path):
    results = _results(tmp_path)
    today = _fingerprints(tmp_path, {"a": "aaaaaaaaaaaa", "b": "bbbbbbbbbbbb", "c": "cccccccccccc"})
    proc = _status("--results", str(results), "--fingerprints", str(today))
    assert proc.returncode == 1, proc.stderr
    lines = proc.stdout.splitlines()
    assert [re.split(r"\s+", line)[:2] for line in lines] == [["lost.md", "stale"], ["report.md", "current"],
                                                              ["sub/old.md", "stale"]]
    assert lines[0].endswith("no provenance recorded")
    assert "c (unknown made it, cccccccccccc now); made before runs were keyed by behaviour" in lines[2]

    # b changes behaviour: the page made from it goes stale, naming b only
    today = _fingerprints(tmp_path, {"a": "aaaaaaaaaaaa", "b": "999999999999", "c": "cccccccccccc"})
    line = _status("--results", str(results), "--fingerprints", str(today)).stdout.splitlines()[1]
    assert line.split()[:2] == ["report.md", "stale"] and line.endswith("b (bbbbbbbbbbbb made it, 999999999999 now)")

    # every page current: exit 0
    for page in ("lost.md", "sub/old.md"):
        (results / page).unlink()
    today = _fingerprints(tmp_path, {"a": "aaaaaaaaaaaa", "b": "bbbbbbbbbbbb"})
    proc = _status("--results", str(results), "--fingerprints", str(today))
    assert (proc.returncode, proc.stdout.split()) == (0, ["report.md", "current"])


@pytest.mark.parametrize("given,message", [("{not json", "not a readable JSON file"),
                                           ('{"a": 1}', "expected {study: fingerprint} with string values")])
def test_results_status_bad_input_is_one_line_and_exit_2(tmp_path, given, message):
    results = _results(tmp_path)
    (tmp_path / "today.json").write_text(given)
    proc = _status("--results", str(results), "--fingerprints", str(tmp_path / "today.json"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"error: --fingerprints {tmp_path / 'today.json'}: {message}"), line
    proc = _status("--results", str(tmp_path / "nowhere"), "--fingerprints", str(tmp_path / "today.json"))
    assert proc.returncode == 2 and proc.stderr.strip() == f"error: --results {tmp_path / 'nowhere'}: not a folder"


@pytest.mark.slow
def test_results_status_end_to_end_measures_todays_fingerprints_from_the_golden_runs(tmp_path):
    """No --fingerprints: the golden runs of the study the page names run (once; then from the cache)."""
    results = tmp_path / "results"
    stamp(_page(results / "report.md"), {"thesis_single": "000000000000"}, "python scripts/report.py ...")
    cache = tmp_path / "cache"
    proc = _status("--results", str(results), "--cache", str(cache))
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "measuring the behaviour of 1 studies" in proc.stderr
    found = re.fullmatch(r"report\.md\s+stale\s+thesis_single \(000000000000 made it, ([0-9a-f]{12}) now\)\n",
                         proc.stdout)
    assert found, proc.stdout
    stamp(results / "report.md", {"thesis_single": found.group(1)}, "python scripts/report.py ...")
    proc = _status("--results", str(results), "--cache", str(cache))
    assert (proc.returncode, proc.stdout.split()) == (0, ["report.md", "current"])
    assert "measuring" not in proc.stderr  # the cache answered

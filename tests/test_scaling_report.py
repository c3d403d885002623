"""The N-agent study's report on real tiny runs: the table holds each run's own numbers, the sweep command remakes
the runs, bad input is a one-line error that writes nothing."""

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from safe_marl.report import find_runs
from safe_marl.report.scaling import sweep_commands

ROOT = Path(__file__).resolve().parents[1]
# Random actions for 160 of 400 frames, episodes of 25 steps: failures, violations and updates all happen.
TINY = ["train.epochs=1", "train.steps_per_epoch=400", "train.eval_steps=50", "train.eval_envs=2",
        "train.log_every=100", "env.num_envs=4", "env.max_steps=25", "algo.start_steps=160", "algo.update_after=60",
        "algo.batch_size=32", "algo.buffer_size=1000", "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=200",
        "safety.pretrain.eval_steps=50", "safety.pretrain.quality_steps=0"]
# The joint layer with a barely trained signal model: its corrections are often infeasible.
SWEEP = ["+experiment=scaling", "agents=2,3", "safety=none,joint", *TINY]
_spec = importlib.util.spec_from_file_location("scaling_report", ROOT / "scripts" / "scaling_report.py")
scaling_report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(scaling_report)


def report_error(capsys, *args) -> str:
    """The script's stderr, after checking that it exits with status 2."""
    with pytest.raises(SystemExit) as exit_:
        scaling_report.main(list(map(str, args)))
    assert exit_.value.code == 2
    return capsys.readouterr().err


def run_script(*args):
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, timeout=300, cwd=ROOT)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """Four real runs made by the scaling sweep (2 and 3 agents, no layer and the learned joint layer)."""
    folder = tmp_path_factory.mktemp("scaling") / "sweep"
    res = run_script(ROOT / "scripts" / "train.py", "-m", *SWEEP, f"hydra.sweep.dir={folder}")
    assert res.returncode == 0, res.stderr[-2000:]
    return folder


def records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def last(rows: list[dict], key: str) -> float:
    return next(r[key] for r in reversed(rows) if key in r)


def table(markdown: str) -> dict[tuple[int, str], list[str]]:
    """The results table's cells by (agents, setting label)."""
    lines = markdown.split("## Results", 1)[1].splitlines()
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines if line.startswith("| ")][1:]
    return {(int(r[0]), r[1]): r for r in rows}


def number(cell: str) -> float:
    return float(cell.split(" ")[0].rstrip("%")) / (100 if cell.endswith("%") else 1)


def test_table_holds_each_runs_numbers(sweep, tmp_path):
    out = tmp_path / "report"
    scaling_report.main([str(sweep), "--out", str(out)])
    markdown = (out / "scaling.md").read_text()
    png = out / "figures" / "scaling.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "![scaling](figures/scaling.png)" in markdown
    cells = table(markdown)
    assert len(cells) == 4
    runs = sorted(p.parent for p in sweep.glob("*/run.json"))  # not the checkpoints' copies
    assert len(runs) == 4
    for run in runs:
        info, rows = json.loads((run / "run.json").read_text()), records(run)
        timing = json.loads((run / "timing.json").read_text())
        n, frames = info["agents"], rows[-1]["step"]
        row = cells[(n, {"none": "Unsafe", "joint": "Joint (learned)"}[info["safety"]])]
        failures = last(rows, "train/failures")
        assert row[2] == "0" and row[3] == f"{failures:.4g} ({failures:.4g})"
        assert number(row[4]) == pytest.approx(last(rows, "train/deep_violations_cumulative") / (frames * n), abs=5e-5)
        assert number(row[5]) == pytest.approx(last(rows, "train/violation_depth_max"), rel=5e-4)
        if info["safety"] == "none":
            assert row[6] == "–"
        else:
            assert number(row[6]) == pytest.approx(last(rows, "safety/infeasible") / (frames * n), abs=5e-5)
        evals = [r for r in rows if "eval/violations" in r][-1]
        reward = sum(evals[f"eval/episode_reward/agent_{i}"] for i in range(n)) / n
        assert number(row[7]) == pytest.approx(reward, rel=5e-4, abs=1e-9)
        assert number(row[8]) == pytest.approx(1000 * timing["total"] / timing["iterations"], rel=5e-4)
        assert number(row[9]) == pytest.approx(1000 * timing["collection"] / timing["iterations"], rel=5e-4)
        assert number(row[10]) == pytest.approx(1000 * timing["updates"] / timing["updates_run"], rel=5e-4)
    # the numbers compared above are not zeros only
    assert number(cells[(3, "Unsafe")][3]) > 0 and number(cells[(3, "Unsafe")][4]) > 0
    assert number(cells[(3, "Joint (learned)")][6]) > 0
    assert f"`python scripts/train.py -m {' '.join(SWEEP[:3])} seed=0 {' '.join(TINY)}`" in markdown
    assert "`train.epochs=1`" in markdown and "seeds used: 0." in markdown
    assert f"`python scripts/scaling_report.py {sweep} --out {out}`" in markdown


def test_sweep_command_counts_missing_runs(sweep):
    runs = [r for r in find_runs([sweep]) if not (r.agents == 3 and r.setting == "none")]
    [(command, present, made)] = sweep_commands(runs)
    assert (present, made) == (3, 4) and "agents=2,3 safety=none,joint seed=0" in command


def test_no_runs_is_a_one_line_error_and_writes_nothing(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    out = tmp_path / "report"
    err = report_error(capsys, tmp_path / "empty", "--out", out)
    assert err.startswith("error: no runs") and len(err.splitlines()) == 1
    assert not out.exists()


def test_two_runs_of_one_seed_are_refused(sweep, tmp_path, capsys):
    run = next(p.parent for p in sweep.glob("*/run.json"))
    shutil.copytree(run, tmp_path / "copy")
    out = tmp_path / "report"
    err = report_error(capsys, sweep, tmp_path / "copy", "--out", out)
    assert "share a (agents, setting, seed)" in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_notes_file_heads_the_page_and_joins_the_regenerate_command(sweep, tmp_path, capsys):
    out = tmp_path / "report"
    err = report_error(capsys, sweep, "--out", out, "--notes-file", tmp_path / "missing.md")
    assert "missing.md" in err and len(err.splitlines()) == 1 and not out.exists()
    notes = tmp_path / "notes.md"
    notes.write_text("Three epochs, seed 0.\n")
    scaling_report.main([str(sweep), "--out", str(out), "--notes-file", str(notes)])
    head = (out / "scaling.md").read_text().split("## Protocol", 1)[0]
    assert "Three epochs, seed 0." in head and f"--notes-file {notes}`" in head

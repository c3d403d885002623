"""scripts/reproduce.py: one command for every committed result, resumable, skipping what is complete."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import safe_marl.cli  # noqa: F401 - registers the config's resolvers
from safe_marl.reproduction import Study, code_fingerprint, expand, reused, updates_bounds

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import reproduce  # noqa: E402

TINY = ["train.epochs=2", "train.steps_per_epoch=40", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
        "env.num_envs=2", "env.max_steps=25", "++safety.pretrain.epochs=1", "++safety.pretrain.steps_per_epoch=200",
        "++safety.pretrain.eval_steps=50", "++safety.pretrain.quality_steps=100"]


def _settings(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("config", overrides=list(overrides)), resolve=True)
    cfg.pop("study")
    if cfg["safety"]["model"] == "none":
        cfg["safety"].pop("pretrain")  # no safety model: its pre-training settings are never read
    return cfg


def test_every_study_expands_to_its_committed_sweep_and_reused_runs_are_the_same_settings():
    runs, members = reproduce.plan(None, ())
    counts = {name: len(m) for name, m in members.items()}
    assert counts == {"thesis_single": 10, "thesis_two": 15, "thesis_code_single": 20, "thesis_code_two": 30,
                      "ablation_two": 135, "ablation_two_reverse": 135, "converged_two": 6 + 5,
                      "joint_two": 10 + 10, "scaling": 30, "baselines_two": 35 + 5, "baselines": 40,
                      "vmas_navigation": 25, "baselines_probe": 4, "baselines_grid": 24, "baselines_v2": 80,
                      "baselines_v2_absorbing": 20}
    # each run once, reused ones not again
    assert len(runs) == len({r.key for r in runs}) == 391 + 75 + 25 + 4 + 24 + 80 + 20
    by_key = {r.key: r for r in runs}
    # a reused run is exactly what the borrowing study's own sweep would have run
    for study in reproduce.STUDIES:
        for run in reused(study, {s.name: expand(s) for s in reproduce.STUDIES}):
            own = [f"+experiment={study.experiment}", *(f"{k}={v}" for k, v in run.params)]
            assert _settings(own) == _settings(by_key[run.key].overrides), (study.name, run.key)


def test_a_study_narrows_its_preset_and_names_its_runs_by_their_values():
    runs = expand(Study("x", "ablation_two_reverse", {"+ablation/to_code": "reward,init", "seed": "2"}))
    assert [r.name for r in runs] == ["to_code-reward__none__2", "to_code-reward__rasm__2", "to_code-reward__rsgsm__2",
                                      "to_code-init__none__2", "to_code-init__rasm__2", "to_code-init__rsgsm__2"]
    assert runs[0].overrides == ("+experiment=ablation_two_reverse", "+ablation/to_code=reward", "safety=none", "seed=2")
    with pytest.raises(ValueError, match="unknown experiment 'nope'; allowed: ablation_two"):
        expand(Study("x", "nope"))
    with pytest.raises(ValueError, match="unknown study 'nope'; allowed: thesis_single"):
        reproduce.plan(["nope"], ())


def test_the_code_fingerprint_follows_result_code_and_the_shortened_protocol_only(tmp_path):
    for part in ("safe_marl/report", "conf/env", "docs", "tests"):
        (tmp_path / part).mkdir(parents=True)
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "train.py").write_text("x = 1\n")
    (tmp_path / "conf" / "env" / "reach.yaml").write_text("dt: 0.01\n")
    base = code_fingerprint(tmp_path)
    (tmp_path / "safe_marl" / "report" / "claims.py").write_text("# reads runs only\n")
    (tmp_path / "docs" / "a.md").write_text("words\n")
    (tmp_path / "tests" / "test_a.py").write_text("def test(): pass\n")
    assert code_fingerprint(tmp_path) == base
    assert code_fingerprint(tmp_path, ("train.epochs=1",)) != base
    (tmp_path / "conf" / "env" / "reach.yaml").write_text("dt: 0.02\n")
    assert code_fingerprint(tmp_path) != base


def test_the_schedule_bounds_the_updates():
    # every episode 300 steps: 10 updates per episode; every episode shorter than 10 steps: one per step
    assert updates_bounds(60_000, 2000, 300, 10, None) == (58_000 // 300 * 10, 58_000)
    assert updates_bounds(60_000, 2000, 300, 10, 0.5) == (29_000, 29_000)


def _records(root: Path) -> dict[str, float]:
    return {p.stem: p.stat().st_mtime_ns for p in (root / ".done").glob("*.json")}


def test_killed_and_restarted_it_finishes_every_run_once_and_writes_the_report(tmp_path):
    """kill -9 mid-way: its runs die with it; the same command again skips what finished, resumes or restarts
    the rest, and writes the study's report."""
    cmd = [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--only", "thesis_single", "--where", "seed=0,1",
           "--jobs", "2",
           "--root", str(tmp_path / "root"), *[f"--set={o}" for o in TINY]]
    env = {**os.environ, "WANDB_MODE": "disabled"}
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path, env=env)
    (root,) = [None]
    deadline = time.time() + 300
    while time.time() < deadline:
        roots = list((tmp_path / "root").glob("*/.done"))
        if roots and list(roots[0].glob("*.json")):
            root = roots[0].parent
            break
        assert first.poll() is None, first.stdout.read()
        time.sleep(0.2)
    assert root is not None, "no run finished in time"
    first.send_signal(signal.SIGKILL)
    first.wait()
    # the kernel signals the runs when the command dies; on a loaded machine they may take a moment to go
    for _ in range(50):
        time.sleep(0.2)
        alive = subprocess.run(["pgrep", "-f", str(root)], capture_output=True, text=True).stdout.split()
        if not alive:
            break
    assert not alive, "a run outlived the killed command"
    before = _records(root)
    assert 1 <= len(before) < 4

    second = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert f"4 runs in 1 studies under {root}: {len(before)} complete and valid, 0 stale" in second.stdout
    assert "CPU floor of the" in second.stdout and "x the floor" in second.stdout
    assert "measured floor of the" in second.stdout and "at the measured floor" in second.stdout
    after = _records(root)
    assert set(after) == {f"thesis_single__{s}__{i}" for s in ("none", "rasm") for i in range(2)}
    assert all(after[k] == v for k, v in before.items())  # finished runs were not run again
    for key in after:
        run = root / "thesis_single" / key.split("__", 1)[1]
        epochs = [json.loads(line)["epoch"] for line in (run / "metrics.jsonl").read_text().splitlines()]
        assert max(epochs) == 1 and (run / "checkpoints" / "epoch_002").is_dir()
        assert json.loads((root / ".done" / f"{key}.json").read_text())["updates"] > 0
    assert (root / "reports" / "report.md").is_file()

    third = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env, timeout=600)
    assert third.returncode == 0, third.stdout[-3000:] + third.stderr[-3000:]
    assert "4 complete and valid, 0 stale (finished under other behaviour: to run again), 0 to resume, 0 to start" \
        in third.stdout
    assert _records(root) == after

    # another machine: the runs' folders gone, their committed records put back; the report is the same page
    records = tmp_path / "records"
    saved = subprocess.run([*cmd, "--save-records", str(records)], capture_output=True, text=True, cwd=tmp_path,
                           env=env, timeout=600)
    assert saved.returncode == 0, saved.stdout[-3000:] + saved.stderr[-3000:]
    assert "4 written, 0 unchanged" in saved.stdout
    assert not list(records.rglob("checkpoints*"))
    page = (root / "reports" / "report.md").read_text()
    shutil.rmtree(root / "thesis_single")
    shutil.rmtree(root / ".done")
    (root / "reports" / "report.md").unlink()
    back = subprocess.run([*cmd, "--restore-records", str(records)], capture_output=True, text=True, cwd=tmp_path,
                          env=env, timeout=600)
    assert back.returncode == 0, back.stdout[-3000:] + back.stderr[-3000:]
    assert "restored 4 complete run(s)" in back.stdout and "4 complete and valid" in back.stdout
    assert (root / "reports" / "report.md").read_text() == page

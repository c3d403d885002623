"""The baselines page: IQM and its bootstrap interval, when lambda settles, the verdicts following the numbers,
the figures, a real Lagrangian run read back, and bad input refused in one line with nothing written."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from safe_marl.report import find_runs
from safe_marl.report.baselines import cells, lambda_settling, setting_label, verdicts
from safe_marl.report.stats import iqm, iqm_ci

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("baselines_report", ROOT / "scripts" / "baselines_report.py")
baselines_report = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(baselines_report)
import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)
STEPS, EPOCHS = 100, 2


def write_run(folder: Path, *, agents=2, seed=0, safety="none", algo="iddpg", lagrangian=False, limit=7.5,
              centralised=False, signal_model="learned", pretrain_epochs=100, failures=(0, 0), lam=None,
              reward=1.0, deep=0, episode_cost=None):
    """A finished run's JSON files: two epochs of two train records and one evaluation each."""
    folder.mkdir(parents=True)
    config = {"train": {"epochs": EPOCHS, "steps_per_epoch": STEPS},
              "algo": {"lagrangian": lagrangian, "cost_limit": limit, "centralised": centralised,
                       "cost": "violations"},
              "safety": {"model": safety, "signal_model": signal_model, "pretrain": {"epochs": pretrain_epochs}}}
    (folder / "run.json").write_text(json.dumps({"name": folder.name, "safety": safety, "algo": algo, "seed": seed,
                                                 "agents": agents, "config": config}))
    rows, k = [], 0
    for epoch in range(EPOCHS):
        for half in (1, 2):
            step = epoch * STEPS + half * STEPS // 2
            row = {"step": step, "epoch": epoch, "train/updates": 10 * (k + 1), "train/failures": failures[k // 2],
                   "train/deep_violations_cumulative": deep * (k + 1) / 4, "train/violation_depth_max": 0.01 * k}
            if lam is not None:
                row.update({f"train/lambda/agent_{i}": lam[k] for i in range(agents)})
            if episode_cost is not None:
                row.update({f"train/episode_cost/agent_{i}": episode_cost[k] for i in range(agents)})
            rows.append(row)
            k += 1
        rows.append({"step": (epoch + 1) * STEPS, "epoch": epoch, "eval/violations": 0.0,
                     **{f"eval/episode_reward/agent_{i}": reward for i in range(agents)}})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "timing.json").write_text(json.dumps({"total": 12.5}))
    return folder


def test_iqm_cuts_a_quarter_from_each_end_and_its_interval_stays_in_range():
    assert iqm(np.array([0.0, 1, 2, 3, 100])) == 2.0  # the middle 3 of 5
    assert iqm(np.array([4.0, 1, 3, 2])) == 2.5  # the middle 2 of 4
    assert math.isnan(iqm(np.array([math.nan])))
    point, low, high = iqm_ci([0, 0, 3, 7, 50])
    assert point == pytest.approx(10 / 3) and 0 <= low <= point <= high <= 50
    assert iqm_ci([0, 0, 0, 0, 0]) == (0.0, 0.0, 0.0)


def test_lambda_settles_where_it_stops_moving_and_counts_the_failures_until_then(tmp_path):
    run = find_runs([write_run(tmp_path / "r", lagrangian=True, algo="iddpg_lag", failures=(30, 40),
                               lam=[0.0, 2.0, 1.02, 1.0])])[0]
    s = lambda_settling(run)
    # lambda's range is 2: within 0.2 of its final 1.0 from the third record (step 150) on
    assert (s.step, s.failures, s.total, s.final) == (150.0, 40.0, 40.0, (1.0, 1.0))
    plain = find_runs([write_run(tmp_path / "p")])[0]
    assert lambda_settling(plain) is None


def test_settings_are_named_from_what_the_run_records(tmp_path):
    runs = {name: find_runs([write_run(tmp_path / name, **kw)])[0] for name, kw in {
        "u": {}, "l": {"lagrangian": True, "limit": 1.0, "centralised": True, "algo": "maddpg_lag"},
        "r": {"safety": "rsgsm"}, "j": {"safety": "joint"},
        "a": {"safety": "joint_analytic", "signal_model": "analytic"},
        "s": {"safety": "rsgsm", "pretrain_epochs": 10}}.items()}
    assert {k: setting_label(r) for k, r in runs.items()} == {
        "u": "Unsafe", "l": "MADDPG-Lag (d=1)", "r": "RSGSM (converged)", "j": "Joint, learned (converged)",
        "a": "Joint, analytic", "s": "RSGSM (10 pre-training epochs)"}


def study(tmp_path, lag_failures=(5, 9), layer_failures=(0, 0), learned_failures=(0, 0)):
    root = tmp_path / "study"
    for seed in range(3):
        write_run(root / f"u{seed}", seed=seed, failures=(50, 90), reward=0.5, deep=400)
        write_run(root / f"l{seed}", seed=seed, algo="iddpg_lag", lagrangian=True, failures=lag_failures,
                  lam=[0.0, 0.5, 0.9, 1.0], reward=0.8, deep=100,
                  episode_cost=[20.0, 12.0, 9.0, 8.0 if seed else 5.0])  # seed 0 ends below the limit 7.5
        write_run(root / f"r{seed}", seed=seed, safety="rsgsm", failures=layer_failures, reward=1.2)
        write_run(root / f"j{seed}", seed=seed, safety="joint", failures=learned_failures, reward=1.1, deep=2)
        write_run(root / f"a{seed}", seed=seed, safety="joint_analytic", signal_model="analytic", reward=1.3)
    return root


def test_verdicts_follow_the_numbers(tmp_path):
    groups = cells(find_runs([study(tmp_path / "a")]))
    text = "\n".join(verdicts(groups))
    assert "2 agents: **yes**. Lagrangian runs: 3 of 3 fail during training, 9-9 hard failures" in text
    assert "Unsafe: IQM 90" in text
    # failures 5 of 9 by mid-training (step 100 of 200); lambda there 0.5; seeds 1, 2 end above the limit
    assert ("in 2 of 3 Lagrangian runs the episode cost was still above the limit over the last tenth of training"
            in text and "a median 56% of a run's failures happened in the first half" in text
            and "(lambda by then: a median 0.5)" in text)
    assert "learned 0, 0, 0, analytic 0, 0, 0" in text and "**no**" not in text
    assert "learned 0.5%, analytic 0.0%" in text
    groups = cells(find_runs([study(tmp_path / "b", lag_failures=(0, 0), learned_failures=(2, 3))]))
    text = "\n".join(verdicts(groups))
    assert "2 agents: **no**. Lagrangian runs: 0 of 3 fail" in text
    assert "learned 3, 3, 3, analytic 0, 0, 0" in text and "quality table" in text


def test_page_from_synthetic_and_real_runs(tmp_path):
    root = study(tmp_path)
    tiny = ["train.epochs=2", "train.steps_per_epoch=300", "train.eval_steps=60", "train.eval_envs=2",
            "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=2000",
            "train.log_every=100", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
            "algo=maddpg_lag", "algo.cost_limit=1", "seed=7"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=tiny)
    real = tmp_path / "real"
    train_script.train(cfg, real, "test_run")
    out = tmp_path / "page"
    page = baselines_report.main([str(root), "--out", str(out)])
    text = page.read_text()
    for section in ("## Verdicts", "## Per setting", "## Aggregates", "## When the multipliers settle",
                    "## Runs used", "Regenerate this page: `python scripts/baselines_report.py"):
        assert section in text, section
    assert (out / "figures" / "baselines_scatter.png").stat().st_size > 1000
    assert (out / "figures" / "baselines_cumulative_failures.png").stat().st_size > 1000
    assert "| 2 | IDDPG-Lag (d=7.5) | 0, 1, 2 | 9, 9, 9 |" in text
    # a real run's records: its own failures and last lambda come through
    (run,) = find_runs([real])
    assert setting_label(run) == "MADDPG-Lag (d=1)"
    s = lambda_settling(run)
    assert s is not None and s.total == run.final("train/failures") and s.final[0] == run.final("train/lambda/agent_0")


def test_two_runs_of_one_cell_and_a_missing_folder_are_refused_and_write_nothing(tmp_path, capsys):
    root = study(tmp_path)
    write_run(root / "dup", seed=0)  # a second Unsafe seed 0
    out = tmp_path / "page"
    with pytest.raises(SystemExit) as exit_:
        baselines_report.main([str(root), "--out", str(out)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "runs share an (agents, setting, seed)" in err and "Unsafe" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        baselines_report.main([str(tmp_path / "nope"), "--out", str(out)])
    assert not out.exists()

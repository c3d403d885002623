"""The report on synthetic runs: every figure is drawn and the claim verdicts follow the numbers."""

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from safe_marl.report import (
    FAILS, FAMILIES, HOLDS, MIXED, ablation_table, all_claims, claims_by_variant, ema, find_runs, finished_runs, group,
    mean_band, side_by_side, variant,
)
from safe_marl.report.claims import c1_zero_violations, c3_episode_length, c5_dominance, c6_action_magnitude
from safe_marl.report.runs import iqm_along
from safe_marl.report.stats import iqm

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ["fig4_1", "fig4_2", "fig4_3", "fig4_4", "fig4_5", "fig4_6", "fig4_7", "fig4_8", "violations_single",
           "violations_two", "failures_two"]


def make_run(root: Path, setting: str, agents: int, seed: int, length: float = 200.0, violations: float = 10.0,
             failures: float = 2.0, reward=lambda t, i: 10.0 * t + i, magnitude: float = 0.5, windows: int = 20,
             norm: float | None = None, reward_kind: str = "absolute", eval_length: float | None = None,
             epochs: int | None = None, step: int = 1000, train_config: dict | None = None,
             other_eval: tuple[str, float] | None = None, updates_per_window: int = 10):
    """A run directory with ``windows`` train records of ``step`` steps, one eval record every 5 windows (an
    epoch); its ``run.json`` records ``epochs`` (default: as many as the windows make) of ``5 step`` steps.
    ``other_eval``: ``(prefix, action magnitude)`` of a second evaluation in each eval record (train.eval_both)."""
    run = root / f"{setting}_{agents}_{seed}"
    run.mkdir(parents=True)
    train = {"epochs": epochs if epochs is not None else -(-windows // 5), "steps_per_epoch": 5 * step,
             **(train_config or {})}
    (run / "run.json").write_text(json.dumps({"safety": setting, "agents": agents, "seed": seed, "reward": reward_kind,
                                              "config": {"train": train}}))
    rng = np.random.default_rng(seed)
    lines = []
    for w in range(1, windows + 1):
        t = w / windows
        rec = {"step": step * w, "epoch": (w - 1) // 5, "train/updates": updates_per_window * w,
               "train/violations_cumulative": violations * t, "train/failures": failures * t,
               "train/deep_violations_cumulative": violations * t / 2, "train/violation_depth_max": 0.01 * violations,
               "train/episode_length": length + rng.normal(0, 1), "time/fps": 1000.0}
        for i in range(agents):
            rec[f"train/episode_reward/agent_{i}"] = float(reward(t, i))
            rec[f"train/actor_loss/agent_{i}"] = -t - i
        lines.append(rec)
        if w % 5 == 0:
            ev = {"step": step * w, "epoch": w // 5 - 1, "eval/violations": 0.0,
                  "eval/episode_length": length if eval_length is None else eval_length}
            ev.update({f"eval/action_abs_mean/agent_{i}": magnitude for i in range(agents)})
            ev.update({f"eval/action_magnitude/agent_{i}": magnitude if norm is None else norm for i in range(agents)})
            ev.update({f"eval/episode_reward/agent_{i}": float(reward(t, i)) for i in range(agents)})
            if other_eval is not None:
                prefix, value = other_eval
                ev.update({k.replace("eval/", f"{prefix}/"): v for k, v in ev.items() if k.startswith("eval/")})
                ev.update({f"{prefix}/action_abs_mean/agent_{i}": value for i in range(agents)})
            lines.append(ev)
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    return run


def thesis_like(root: Path, c1_holds: bool, c3_holds: bool, seeds=(0, 1, 2)):
    for s in seeds:
        make_run(root, "none", 1, s, violations=40.0, failures=5.0, reward=lambda t, i: 20 + 10 * t)
        make_run(root, "rasm", 1, s, violations=0.0 if c1_holds else 30.0, failures=0.0 if c1_holds else 3.0,
                 reward=lambda t, i: 5 + 40 * t)
        lengths = {"none": 300.0, "rsgsm": 200.0, "rasm": 100.0} if c3_holds else \
            {"none": 100.0, "rsgsm": 200.0, "rasm": 300.0}
        for setting, length in lengths.items():
            make_run(root, setting, 2, s, length=length, magnitude={"rasm": 0.9, "rsgsm": 0.6, "none": 0.3}[setting])


@pytest.mark.parametrize("c1, c3", [(True, True), (False, False)])
def test_report_draws_every_figure_and_verdicts_follow_the_numbers(c1, c3, tmp_path):
    thesis_like(tmp_path / "runs", c1, c3)
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "scripts" / "report.py"), str(tmp_path / "runs"), "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    for name in FIGURES:
        png = out / "figures" / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000, name
    report = (out / "report.md").read_text()
    assert "| **C1** single agent" in report and "| **C6**" in report
    c1_line = next(line for line in report.splitlines() if line.startswith("| **C1**"))
    c3_line = next(line for line in report.splitlines() if line.startswith("| **C3**"))
    assert f"**{HOLDS if c1 else FAILS}**" in c1_line
    assert f"**{HOLDS if c3 else FAILS}**" in c3_line
    assert "C2: holds" in res.stdout  # safe starts lower (5 < 20) and ends higher (45 > 30)
    assert "C6: holds" in res.stdout  # magnitudes 0.9 > 0.6 > 0.3
    assert all(f"figures/{name}.png" in report for name in FIGURES)
    safety = report.split("## Safety while training", 1)[1].split("## Claims", 1)[0]
    unsafe_single = next(line for line in safety.splitlines() if line.startswith("| 1 | Unsafe"))
    assert "| 3 | 5 (5, 5, 5) | 0.10% | 0.4 |" in unsafe_single  # 40 / 2 deep agent-steps of 20000 frames


def test_c3_mixed_when_seeds_disagree(tmp_path):
    # one seed with a large gap carries the means (227 > 200 > 173); the other two seeds are reversed
    for s, lengths in enumerate([(300, 200, 100), (190, 200, 210), (190, 200, 210)]):
        for setting, length in zip(("none", "rsgsm", "rasm"), lengths):
            make_run(tmp_path, setting, 2, s, length=float(length))
    groups = {s: r for (a, s), r in group(find_runs([tmp_path])).items()}
    claim = c3_episode_length(groups)
    assert claim.verdict == MIXED
    assert "1/3 seeds" in claim.summary


def test_c1_is_decided_by_hard_failures_and_reports_violation_depth(tmp_path):
    for s in range(3):
        make_run(tmp_path, "none", 1, s, violations=40.0, failures=5.0)
        make_run(tmp_path, "rasm", 1, s, violations=12.0, failures=0.0 if s else 1.0)
    groups = {s: r for (a, s), r in group(find_runs([tmp_path])).items()}
    claim = c1_zero_violations(groups["rasm"], groups["none"])
    assert claim.verdict == MIXED  # mean safe failures 1/3 > 0, but 2/3 seeds have none
    assert "in 2/3 seeds" in claim.summary
    # 12 * 1 / 2 = 6 deep agent-steps of 20000 -> 0.03%; deepest 0.12
    assert "safe 0.03%" in claim.summary and "safe 0.12" in claim.summary
    assert claim.per_seed[1]["safe_failures"] == 0 and claim.per_seed[0]["unsafe_max_depth"] == pytest.approx(0.4)
    for s in range(3, 6):
        make_run(tmp_path / "clean", "none", 1, s, failures=5.0)
        make_run(tmp_path / "clean", "rasm", 1, s, violations=12.0, failures=0.0)
    groups = {s: r for (a, s), r in group(find_runs([tmp_path / "clean"])).items()}
    assert c1_zero_violations(groups["rasm"], groups["none"]).verdict == HOLDS  # violations alone do not decide


def test_c5_plateau_is_tested_only_under_the_delta_reward(tmp_path):
    lead = lambda t, i: 50.0 if i == 0 else 5.0  # noqa: E731  (agent 0 leads throughout)
    for s in range(3):
        make_run(tmp_path / "abs", "rsgsm", 2, s, reward=lead)
        make_run(tmp_path / "delta", "rsgsm", 2, s, reward=lead, reward_kind="delta")
    absolute = c5_dominance({"rsgsm": find_runs([tmp_path / "abs"])})
    assert absolute.verdict == HOLDS and "not applicable" in absolute.summary and "absolute reward" in absolute.summary
    # under delta the follower's actor loss (-1 - t) must be near 0.1: it is not
    delta = c5_dominance({"rsgsm": find_runs([tmp_path / "delta"])})
    assert delta.verdict == MIXED and "not applicable" not in delta.summary and "0/3 seeds" in delta.summary


def test_c3_and_c6_report_the_second_measure(tmp_path):
    for s in range(3):
        for setting, length, abs_mean, norm in (("none", 300, 0.3, 0.9), ("rsgsm", 200, 0.6, 0.6), ("rasm", 100, 0.9, 0.3)):
            make_run(tmp_path, setting, 2, s, length=float(length), eval_length=300.0 - length, magnitude=abs_mean,
                     norm=norm)
    groups = {s: r for (a, s), r in group(find_runs([tmp_path])).items()}
    c3, c6 = c3_episode_length(groups), c6_action_magnitude(groups)
    assert c3.verdict == HOLDS and "evaluation (does not hold)" in c3.summary and c3.per_seed[0]["eval_rasm"] == 200
    assert c6.verdict == HOLDS and "mean norm ||a|| (does not hold)" in c6.summary


def test_leader_is_whichever_agent_leads(tmp_path):
    run_dir = make_run(tmp_path, "rsgsm", 2, 0, reward=lambda t, i: 50.0 if i == 1 else 5.0)
    run = find_runs([run_dir])[0]
    assert run.leader() == 1
    lead, other = run.ranked("train/episode_reward/")
    assert np.all(lead == 50.0) and np.all(other == 5.0)


def test_ema_and_band():
    x = np.array([1.0, np.nan, 3.0])
    np.testing.assert_allclose(ema(x, 0.6), [1.0, 1.0, 0.6 * 1 + 0.4 * 3])
    mean, low, high = mean_band([np.array([1.0, 2.0]), np.array([3.0, 4.0])])
    np.testing.assert_allclose(mean, [2.0, 3.0])
    # two seeds: the bootstrap means are 1, 2 or 3 (resp. 2, 3, 4); the 95% interval spans the extremes
    np.testing.assert_allclose(low, [1.0, 2.0])
    np.testing.assert_allclose(high, [3.0, 4.0])
    # the band never leaves the range of the data (a t-band on 3 seeds of lengths near 0 would go negative)
    lengths = [np.array([0.0, 1.0]), np.array([0.0, 2.0]), np.array([30.0, 3.0])]
    mean, low, high = mean_band(lengths)
    assert (low >= 0).all() and (high <= 30).all() and (low <= mean).all() and (mean <= high).all()


def test_the_iqm_band_centres_on_the_iqm_of_each_point_and_skips_nans():
    rng = np.random.default_rng(3)
    curves = [rng.normal(size=6) for _ in range(7)]
    curves[2][4] = np.nan
    stack = np.stack(curves)
    np.testing.assert_allclose(iqm_along(stack), [iqm(stack[:, t]) for t in range(6)])
    centre, low, high = mean_band(curves, centre="iqm")
    np.testing.assert_allclose(centre, [iqm(stack[:, t]) for t in range(6)])
    assert (low <= centre).all() and (centre <= high).all()
    assert not np.allclose(centre, mean_band(curves)[0])  # an outlier-robust centre, not the mean
    with pytest.raises(ValueError, match="centre must be 'mean' or 'iqm', got 'median'"):
        mean_band(curves, centre="median")


def test_no_runs_is_a_clear_error(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"), str(tmp_path)], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and "error: no runs" in res.stderr and "Traceback" not in res.stderr


def test_all_claims_report_missing_settings(tmp_path):
    make_run(tmp_path, "none", 2, 0)
    groups = {s: r for (a, s), r in group(find_runs([tmp_path])).items()}
    verdicts = [c.verdict for c in all_claims({}, groups)]
    assert all(v.startswith("not measured") for v in verdicts[:4])


def _with_protocol(run_dir: Path, **choice):
    info = json.loads((run_dir / "run.json").read_text())
    info["protocol"] = {f: choice.get(f, choice.get("base", "text")) for f in FAMILIES}
    (run_dir / "run.json").write_text(json.dumps(info))


def test_protocol_variants_side_by_side_and_ablation_table(tmp_path):
    lengths = {"text": (300, 200, 100), "code": (100, 200, 300), "code, reward=text": (300, 200, 100)}
    for name, (none, rsgsm, rasm) in lengths.items():
        base, *flip = name.split(", ")
        extra = dict(f.split("=") for f in flip)
        for s in range(3):
            for setting, length in (("none", none), ("rsgsm", rsgsm), ("rasm", rasm)):
                run = make_run(tmp_path / name.replace(", ", "_"), setting, 2, s, length=float(length))
                _with_protocol(run, base=base, **extra)
    runs = find_runs([tmp_path])
    assert [variant(r) for r in runs if r.path.parent.name == "code_reward=text"][0] == "code, reward=text"
    claims = claims_by_variant(runs)
    assert list(claims) == ["text", "code", "code, reward=text"]
    table = side_by_side(claims)
    c3 = next(line for line in table if line.startswith("| **C3**"))
    assert c3.count("**holds**") == 1 and c3.count("**does not hold**") == 1 and "none 300 > rsgsm 200" in c3
    ablation = ablation_table(claims, "code")
    assert ablation[0].startswith("| variant | rows | seeds | C3 | C4 | C5 | C6 |")  # C1-C2 need single-agent runs
    flipped = next(line for line in ablation if line.startswith("| code, reward=text"))
    assert flipped.startswith("| code, reward=text | 1 | 3 |") and "**holds**: none 300" in flipped
    assert ablation_table(claims, "text") == []  # no text-based ablations here


def _with_quality(run_dir: Path, sign: list[float], cosine: float = 0.9, unconverged: int = 0):
    """Add the pre-training quality record (epoch -1) that a learned safety model logs."""
    record = {"step": 0, "epoch": -1, "safety/quality/unconverged_heads": float(unconverged)}
    for k, s in enumerate(sign):
        record.update({f"safety/quality/sign_accuracy/signal_{k}": s, f"safety/quality/cosine/signal_{k}": cosine,
                       f"safety/quality/mse/signal_{k}": 2e-4, f"safety/quality/best_mse/signal_{k}": 1e-4,
                       f"safety/quality/zero_mse/signal_{k}": 1e-3, f"safety/quality/converged/signal_{k}": 1.0})
    metrics = run_dir / "metrics.jsonl"
    metrics.write_text(json.dumps(record) + "\n" + metrics.read_text())


def test_protocol_report_puts_variants_side_by_side_with_ablation_quality_and_cost(tmp_path):
    lengths = {"text": (300, 200, 100), "code": (100, 200, 300), "code, reward=text": (300, 200, 100),
               "code, geometry=text": (100, 200, 300)}
    for name, (none, rsgsm, rasm) in lengths.items():
        base, *flip = name.split(", ")
        extra = dict(f.split("=") for f in flip)
        for s in range(2):  # the same (setting, seed) in every variant: allowed across variants
            for setting, length in (("none", none), ("rsgsm", rsgsm), ("rasm", rasm)):
                run = make_run(tmp_path / "runs" / name.replace(", ", "_"), setting, 2, s, length=float(length))
                _with_protocol(run, base=base, **extra)
                (run / "timing.json").write_text(json.dumps({"total": 30.0, "run_started_at": 0.0}))
                if setting == "rsgsm":
                    _with_quality(run, sign=[1.0, 1.0, 0.98, 1.0, 0.75 if base == "code" else 0.85, 0.95],
                                  unconverged=2)
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"), str(tmp_path / "runs"), "--out",
                          str(out)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "24 runs in 4 protocol variants" in res.stdout
    report = (out / "report.md").read_text()
    side = report.split("## The claims under both protocols", 1)[1].split("## Ablation", 1)[0]
    c3 = next(line for line in side.splitlines() if line.startswith("| **C3**"))
    assert c3.count("**holds**") == 1 and c3.count("**does not hold**") == 1
    ablation = report.split("## Ablation: protocol=code", 1)[1]
    assert any(line.startswith("| code, reward=text | 1 | 2 |") for line in ablation.splitlines())
    drive = next(line for line in ablation.splitlines() if line.startswith("- **C3**"))
    assert "**does not hold**" in drive and "Changed by 1 of 2 flips: reward=text gives **holds**" in drive
    quality = report.split("## Constraint-model quality after pre-training", 1)[1].split("##", 1)[0]
    code_row = next(line for line in quality.splitlines() if line.startswith("| code | 2 | RSGSM"))
    # box heads 1, 1, 0.98, 1 -> mean 0.995, worst 0.98; separation 0.75, 0.95 -> mean 0.85; MSEs summed over 6
    assert "| 2 | 0.995 (0.98) | 0.9 | 0.85 (0.75) | 0.9 | 0.0012 / 0.0006 / 0.006 | 2 of 6 |" in code_row
    cost = report.split("## What the runs cost", 1)[1].split("##", 1)[0]
    assert next(line for line in cost.splitlines() if line.startswith("| text |")).startswith("| text | 6 |")
    assert "| 30.0 |" in cost
    for base in ("text", "code"):
        assert f"## protocol={base}" in report and (out / "figures" / base / "fig4_3.png").is_file()
    assert not (out / "figures" / "code, reward=text").exists()  # ablation variants: tables only


def test_report_refuses_two_runs_of_one_seed_in_one_variant(tmp_path):
    for copy in ("a", "b"):
        _with_protocol(make_run(tmp_path / copy, "rsgsm", 2, 0), base="code")
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "report.py"), str(tmp_path), "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "protocol='code', agents=2, setting='rsgsm', seed=0" in res.stderr
    assert not (tmp_path / "out").exists()


def test_single_agent_dalal_runs_feed_c1_and_c2(tmp_path):
    for s in range(3):
        make_run(tmp_path, "none", 1, s, failures=5.0, reward=lambda t, i: 20 + 10 * t)
        make_run(tmp_path, "dalal", 1, s, failures=0.0, violations=0.0, reward=lambda t, i: 5 + 40 * t)
    single = {s: r for (a, s), r in group(find_runs([tmp_path])).items() if a == 1}
    c1, c2 = all_claims(single, {})[:2]
    assert c1.verdict == HOLDS and c2.verdict == HOLDS


def test_ordering_headline_shows_the_measured_relation(tmp_path):
    for s in range(2):
        for setting, length in (("none", 100.0), ("rsgsm", 300.0), ("rasm", 200.0)):
            make_run(tmp_path, setting, 2, s, length=length)
    claim = c3_episode_length({s: r for (a, s), r in group(find_runs([tmp_path])).items()})
    assert claim.verdict == FAILS and re.fullmatch(r"none [\d.]+ < rsgsm [\d.]+ > rasm [\d.]+ \(stay in: "
                                                  r"none 0/2, rsgsm 2/2, rasm 2/2\)", claim.headline)


def test_notes_file_goes_to_the_head_and_into_the_regenerate_command(tmp_path):
    make_run(tmp_path / "runs", "rsgsm", 2, 0)
    notes = tmp_path / "notes.md"
    notes.write_text("Ran on 2 cores; seeds 0-4.\n")
    script = [sys.executable, str(ROOT / "scripts" / "report.py"), str(tmp_path / "runs"), "--out", str(tmp_path / "out")]
    missing = subprocess.run([*script, "--notes-file", str(tmp_path / "nope.md")], capture_output=True, text=True,
                             timeout=120)
    assert missing.returncode == 2 and "nope.md" in missing.stderr and "Traceback" not in missing.stderr
    assert not (tmp_path / "out").exists()
    res = subprocess.run([*script, "--notes-file", str(notes)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    head = (tmp_path / "out" / "report.md").read_text().split("## Runs", 1)[0]
    assert "Ran on 2 cores; seeds 0-4." in head and f"--notes-file {notes}`" in head


def _report(args, capsys):
    """scripts/report.py's main in process: ``(exit code, stdout, stderr)``."""
    spec = importlib.util.spec_from_file_location("report_script", ROOT / "scripts" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    try:
        module.main([str(a) for a in args])
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_finished_is_every_recorded_epoch_done(tmp_path):
    done = find_runs([make_run(tmp_path, "rsgsm", 2, 0)])[0]
    assert done.length == (4, 5000) and done.epochs_done() == 4 and done.finished
    for windows, epochs_done in ((10, 2), (12, 2), (4, 0)):  # killed at an epoch's end, within one, in the first
        killed = find_runs([make_run(tmp_path / f"killed_{windows}", "rsgsm", 2, 0, windows=windows, epochs=4)])[0]
        assert killed.epochs_done() == epochs_done and not killed.finished
    legacy = tmp_path / "legacy" / "run"
    legacy.mkdir(parents=True)
    (legacy / "run.json").write_text(json.dumps({"safety": "none", "agents": 2, "seed": 0}))
    (legacy / "metrics.jsonl").write_text(json.dumps({"step": 5, "epoch": 0}) + "\n")
    (old,) = find_runs([legacy])
    assert old.length is None and old.epochs_done() is None and old.finished
    with pytest.raises(ValueError, match=r"no finished runs: all 1 left out .*killed_4.*0 of 4 epochs done"):
        finished_runs(find_runs([tmp_path / "killed_4"]))


def test_report_leaves_out_unfinished_runs_and_lists_the_runs_it_used(tmp_path, capsys):
    for s in (0, 1):
        make_run(tmp_path / "runs", "rsgsm", 2, s)
    killed = make_run(tmp_path / "runs", "rsgsm", 2, 2, windows=12, epochs=4)  # killed in its third epoch
    out = tmp_path / "out"
    code, stdout, stderr = _report([tmp_path / "runs", "--out", out], capsys)
    assert code == 0, stderr
    assert f"warning: left out {killed}: unfinished, 2 of 4 epochs done (4 epochs x 5000 steps recorded)" in stderr
    assert "2 runs, " in stdout
    report = (out / "report.md").read_text()
    used = report.split("## Runs used", 1)[1].split("\n## ", 1)[0]
    assert "- 2 runs of 4 epochs x 5000 steps (`train.epochs x train.steps_per_epoch`)." in used
    assert all(f"- `{tmp_path / 'runs' / f'rsgsm_2_{s}'}`" in used for s in (0, 1))
    assert f"- {killed}: unfinished, 2 of 4 epochs done" in used.split("Left out, unfinished (1):", 1)[1]
    runs_table = report.split("## Runs\n", 1)[1].split("##", 1)[0]
    assert "| 2 | RSGSM | 0, 1 |" in runs_table


def test_report_refuses_runs_of_one_variant_with_different_lengths(tmp_path, capsys):
    long = make_run(tmp_path / "runs" / "long", "rsgsm", 2, 0, windows=70, step=200)  # 14 epochs x 1000 steps
    short = make_run(tmp_path / "runs" / "short", "none", 2, 0, windows=5, step=16)  # 1 epoch x 80 steps
    code, _, stderr = _report([tmp_path / "runs", "--out", tmp_path / "out"], capsys)
    assert code == 2 and len(stderr.strip().splitlines()) == 1
    assert stderr.startswith("error: runs of different protocol lengths: ")
    assert f"14 epochs x 1000 steps (1 run, e.g. {long})" in stderr
    assert f"1 epoch x 80 steps (1 run, e.g. {short})" in stderr
    assert not (tmp_path / "out").exists()
    _with_protocol(short, base="code")  # another variant may have its own length: each is stated
    code, _, stderr = _report([tmp_path / "runs", "--out", tmp_path / "out"], capsys)
    assert code == 0, stderr
    used = (tmp_path / "out" / "report.md").read_text().split("## Runs used", 1)[1].split("\n## ", 1)[0]
    assert "- protocol=text: 1 run of 14 epochs x 1000 steps" in used
    assert "- protocol=code: 1 run of 1 epoch x 80 steps" in used


def test_regimes_count_the_seeds_that_stay_in_and_their_updates(tmp_path):
    from safe_marl.report.figures import label
    from safe_marl.report.regimes import count, late_length, regime_table, stays_in

    for s, (length, updates) in enumerate([(300.0, 10), (35.0, 60), (298.0, 12)]):
        make_run(tmp_path, "none", 2, s, length=length, updates_per_window=updates)
    runs = sorted(find_runs([tmp_path]), key=lambda r: r.seed)
    assert [stays_in(r) for r in runs] == [True, False, True] and abs(late_length(runs[1]) - 35) < 3
    assert count(runs) == "2/3"
    table = regime_table({"code": group(runs)}, label)
    row = next(line for line in table if line.startswith("| code | 2 | Unsafe"))
    assert "| 2/3 |" in row and "| 200-240 | 1200-1200 |" in row  # 20 windows x 10/12 and x 60 updates
    assert row.endswith("| eval: 1/3 |")  # the last evaluation at max_steps = 300: the seed of length 300 only


def test_code_runs_with_both_evaluations_get_a_column_each_and_the_ablation_base_its_flips_seeds(tmp_path, capsys):
    """C6 reads evaluations: under protocol=code it is measured on the run's own (frozen-target) evaluation and on
    its fresh one; the ablation's base row is measured on the seeds the flips ran."""
    code = {"eval_observation": "frozen_target", "eval_both": True}
    magnitude = {"rasm": 0.9, "rsgsm": 0.6, "none": 0.3}  # the code's own evaluation: C6 holds
    fresh = {"rasm": 0.3, "rsgsm": 0.6, "none": 0.9}  # fresh observations: reversed
    for s in range(4):
        for setting in ("none", "rsgsm", "rasm"):
            _with_protocol(make_run(tmp_path / "code", setting, 2, s, magnitude=magnitude[setting], train_config=code,
                                    other_eval=("eval_fresh", fresh[setting])), base="code")
            if s < 2:
                _with_protocol(make_run(tmp_path / "flip", setting, 2, s, magnitude=magnitude[setting],
                                        train_config=code, other_eval=("eval_fresh", fresh[setting])),
                               base="code", reward="text")
            _with_protocol(make_run(tmp_path / "text", setting, 2, s, magnitude=magnitude[setting]), base="text")
    out = tmp_path / "report"
    code_, _, err = _report([tmp_path / d for d in ("code", "flip", "text")] + ["--out", out], capsys)
    assert code_ == 0, err
    text = (out / "report.md").read_text()
    head = next(line for line in text.splitlines() if line.startswith("| claim | rests on |"))
    assert head.endswith("| protocol=text | protocol=code, frozen-target evaluation, as the code | "
                         "protocol=code, fresh-observation evaluation |")
    c6 = next(line for line in text.splitlines() if line.startswith("| **C6**"))
    assert "| evaluation (executed actions) |" in c6
    assert [cell.split("**")[1] for cell in c6.split(" | ")[2:]] == [HOLDS, HOLDS, FAILS]
    assert "The base row `code` is measured on seeds 0, 1, the seeds the flips ran, of its 4." in text
    ablation = next(line for line in text.splitlines() if line.startswith("| variant | rows | seeds |"))
    assert ablation.endswith("| C6 | C6 (frozen-target evaluation, as the code) | C6 (fresh-observation evaluation) |")
    base_row = next(line for line in text.splitlines() if line.startswith("| code | – | 2 |"))
    assert base_row.endswith(f"**{FAILS}**: rasm 0.3 < rsgsm 0.6 < none 0.9 |")
    assert "## Regimes: seeds by outcome, every variant" in text
    assert (out / "figures" / "code" / "fig4_6_fresh.png").is_file()
    assert (out / "figures" / "code" / "regimes_two.png").is_file()

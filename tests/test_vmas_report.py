"""The VMAS page: the collisions planted in run folders come out, charged with pre-training; the verdicts follow
the numbers; R² is right on models whose fit is known; unfinished runs are listed, duplicates refused in one line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("vmas")

import torch  # noqa: E402
from folder_helpers import Payload  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from safe_marl.report import find_runs, finished_runs  # noqa: E402
from safe_marl.report.vmas import cells, check_runs, numbers, setting_label, verdicts, write_vmas_page  # noqa: E402
from safe_marl.report.vmas_fit import FreshData, model_fit, signal_r2  # noqa: E402
from safe_marl.safety import ConstraintModel, save_constraint_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
AGENTS, EPOCHS, STEPS = 2, 2, 64  # two agents: one separation signal; the fit data env holds 4 envs
ENV = {"scenario": "navigation", "n_agents": AGENTS, "num_envs": 4, "max_steps": 20, "seed": 0, "margin": 0.02,
       "lookahead": 0.3, "contact": 0.005, "scenario_kwargs": {}}
FAST_FIT = 200


def write_run(folder: Path, *, seed=0, safety="none", lagrangian=False, centralised=False, train=(10, 20),
              pretrain=None, rewards=(1.0, 2.0), contact=0.5, epochs_done=EPOCHS, model=None, env=ENV):
    """A run folder as the trainer writes it: run.json, metrics.jsonl (train/eval records, pre-training's at
    epoch -1), fingerprint.json, and pretrain.json / safety_model.pt where given."""
    folder.mkdir(parents=True)
    config = {"env": env, "train": {"epochs": EPOCHS, "steps_per_epoch": STEPS},
              "algo": {"lagrangian": lagrangian, "centralised": centralised, "cost_limit": 1.0},
              "safety": {"model": safety, "pretrain": {"epochs": 1, "steps_per_epoch": 100, "eval_steps": 40,
                                                       "num_envs": 4}}}
    info = {"name": f"{safety}__{seed}", "study": "vmas_navigation", "safety": safety, "algo": "iddpg",
            "seed": seed, "agents": AGENTS, "config": config}
    (folder / "run.json").write_text(json.dumps(info))
    rows = [{"step": 0, "epoch": -1, "safety/pretrain/eval_loss/signal_0": 4e-4}] if model is not None else []
    for epoch in range(epochs_done):
        rows.append({"step": (epoch + 1) * STEPS, "epoch": epoch, "train/updates": 5.0 * (epoch + 1),
                     "train/violations_cumulative": float(train[epoch]),
                     **{f"train/episode_cost/agent_{i}": 0.5 for i in range(AGENTS)}})
        rows.append({"step": (epoch + 1) * STEPS, "epoch": epoch, "eval/violations": contact,
                     **{f"eval/episode_reward/agent_{i}": rewards[epoch] + i for i in range(AGENTS)}})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "fingerprint.json").write_text(json.dumps({"study": "vmas_navigation", "fingerprint": "abc123"}))
    if pretrain is not None:
        (folder / "pretrain.json").write_text(json.dumps({"env_steps": 140, "agent_steps": 280,
                                                          "violations": pretrain, "cost": pretrain, "failures": 3}))
    if model is not None:
        save_constraint_model(model, folder / "safety_model.pt")
    return folder


def silent_model(kind="rsgsm") -> ConstraintModel:
    """A model whose last layer is zero: g = 0, so it predicts no change (c' = c) exactly."""
    model = ConstraintModel(kind, AGENTS, AGENTS - 1, hidden=(8,), state_dim=4, action_dim=2)
    with torch.no_grad():
        model.heads.weights[-1].zero_()
        model.heads.biases[-1].zero_()
    return model


def study(root: Path, pre=30) -> Path:
    for seed, (u, r) in enumerate(((100, 40), (120, 50))):
        write_run(root / f"vmas-unsafe__{seed}", seed=seed, train=(u // 2, u), rewards=(1.0, 2.0), contact=0.5)
        write_run(root / f"vmas-rsgsm__{seed}", seed=seed, safety="rsgsm", train=(r // 2, r), pretrain=pre,
                  rewards=(1.0, 3.0), contact=0.1, model=silent_model())
        write_run(root / f"vmas-iddpg_lag__{seed}", seed=seed, lagrangian=True, train=(60, 130), rewards=(0.0, 1.0))
    return root


def test_r2_is_one_for_a_perfect_prediction_and_the_no_change_reference_for_c_prime_equal_c():
    torch.manual_seed(0)
    c = torch.randn(50, 3, 2)
    data = TensorDict({"state": torch.zeros(50, 3, 4), "constraint": c, "action": torch.zeros(50, 3, 2),
                       "next_constraint": c + 0.1 + torch.randn(50, 3, 2)}, batch_size=[50])

    class Oracle:
        def predict(self, state, constraint, action):
            return data["next_constraint"]

    class Still:
        def predict(self, state, constraint, action):
            return constraint

    r2, still, mse = signal_r2(Oracle(), data)
    assert torch.allclose(r2, torch.ones(2, dtype=r2.dtype)) and torch.all(mse == 0)
    change = (data["next_constraint"] - c).flatten(0, 1).double()
    expected = 1 - change.square().mean(0) / change.var(0, unbiased=False)
    assert torch.allclose(signal_r2(Still(), data)[0], expected) and torch.allclose(still, expected)
    assert torch.all(still <= 0)  # predicting no change never beats the mean change


def test_a_planted_model_is_scored_on_fresh_vmas_data(tmp_path):
    run = find_runs([write_run(tmp_path / "r", safety="rsgsm", pretrain=5, model=silent_model())])[0]
    fresh = FreshData(FAST_FIT)
    fit = model_fit(run, fresh)
    assert fit.kind == "rsgsm" and len(fit.r2) == AGENTS - 1
    assert fit.r2 == pytest.approx(fit.still) and fit.r2[0] <= 0  # g = 0 predicts no change, exactly
    assert fit.pretrain_mse == (4e-4,)
    untrained = ConstraintModel("rsgsm", AGENTS, AGENTS - 1, hidden=(8,))
    other = find_runs([write_run(tmp_path / "u", safety="rsgsm", pretrain=5, model=untrained)])[0]
    assert model_fit(other, fresh).r2[0] < 0.1  # small random gradients explain nothing
    assert model_fit(find_runs([write_run(tmp_path / "n")])[0], fresh) is None
    joint = find_runs([write_run(tmp_path / "j", safety="joint", pretrain=5, model=silent_model("rgsm"))])[0]
    assert model_fit(joint, fresh).kind == "rgsm"
    wrong = find_runs([write_run(tmp_path / "w", safety="joint", pretrain=5, model=silent_model())])[0]
    with pytest.raises(ValueError, match="a 'rsgsm' model in a 'joint' run"):
        model_fit(wrong, fresh)


def test_a_model_file_that_would_run_code_is_refused_unrun(tmp_path):
    folder = write_run(tmp_path / "r", safety="rsgsm", pretrain=5)
    torch.save({"config": Payload(tmp_path / "ran"), "state_dict": {}}, folder / "safety_model.pt")
    with pytest.raises(ValueError, match="not a constraint model"):
        model_fit(find_runs([folder])[0], FreshData(FAST_FIT))
    assert not (tmp_path / "ran").exists()


def test_numbers_and_verdicts_follow_the_planted_collisions(tmp_path):
    runs = find_runs([study(tmp_path / "a")])
    assert list(cells(runs)) == ["Unsafe", "RSGSM", "IDDPG-Lag (d=1)"]  # page order
    assert {setting_label(r) for r in runs} == {"Unsafe", "RSGSM", "IDDPG-Lag (d=1)"}
    nums = {r.path: numbers(r) for r in runs}
    rsgsm = nums[tmp_path / "a" / "vmas-rsgsm__1"]
    assert (rsgsm.pretrain, rsgsm.train, rsgsm.total) == (30, 50, 80)
    assert nums[tmp_path / "a" / "vmas-unsafe__0"].pretrain == 0  # no layer, no pre-training
    assert rsgsm.reward_last == 3.5 and rsgsm.reward_last3 == 2.5 and rsgsm.contact_rate == 0.1
    groups = cells(runs)
    text = "\n".join(verdicts(groups, nums, {}))
    assert "**RSGSM** had fewer training collisions than Unsafe on 2/2 seeds (mean 45 against 110: -59%)" in text
    # saving 110 - 45 = 65 per seed; pre-training 30 of it
    assert ("fewer collisions in total on 2/2 seeds; its pre-training's 30 collisions per seed were 46% of the saving "
            "(65)") in text
    assert "**IDDPG-Lag (d=1)** had fewer training collisions than Unsafe on 0/2 seeds" in text
    assert "last tenth of training: 0.5 (limit d=1), above the limit on 0/2 seeds" in text
    assert "Not measured (no finished run): Joint, MADDPG-Lag" in text
    eaten = find_runs([study(tmp_path / "b", pre=80)])
    text = "\n".join(verdicts(cells(eaten), {r.path: numbers(r) for r in eaten}, {}))
    assert "fewer collisions in total on 0/2 seeds; its pre-training's 80 collisions per seed ate the whole" in text


def test_page_lists_unfinished_runs_and_holds_the_numbers(tmp_path):
    root = study(tmp_path / "runs")
    write_run(root / "vmas-joint__0", safety="joint", epochs_done=1)
    kept, left_out = finished_runs(find_runs([root]))
    page = write_vmas_page(tmp_path / "out" / "vmas.md", kept, left_out, "cmd", "A note.", FreshData(FAST_FIT))
    text = page.read_text()
    assert "| RSGSM | 1 | 30 + 50 = 80 | 3.500 / 2.500 | 0.1 |" in text
    assert "| RSGSM | 0, 1 | 30 ± 0 | 45 ± 7 (40–50) | 75 ± 7 (70–80) |" in text
    assert "vmas-joint__0: unfinished, 1 of 2 epochs done" in text and "A note." in text
    assert "| RSGSM | rsgsm | 0, 1 | 0 (1) |" in text  # the fit table
    assert (tmp_path / "out" / "figures" / "vmas_collisions.png").stat().st_size > 0
    assert (tmp_path / "out" / "figures" / "vmas_eval_reward.png").stat().st_size > 0


def test_cli_writes_the_page_with_its_provenance(tmp_path):
    root = study(tmp_path / "runs")
    out = tmp_path / "out"
    cmd = [sys.executable, str(ROOT / "scripts" / "vmas_report.py"), str(root), "--out", str(out),
           "--fit-steps", str(FAST_FIT)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    text = (out / "vmas.md").read_text()
    assert "Regenerate this page: `python scripts/vmas_report.py" in text and "--fit-steps 200`" in text
    assert "`python scripts/reproduce.py --only vmas_navigation`" in text and "`vmas_navigation` abc123" in text
    assert json.loads((out / "provenance.json").read_text())["vmas.md"]["studies"] == {"vmas_navigation": "abc123"}


def test_two_runs_of_one_setting_and_seed_are_refused_in_one_line(tmp_path):
    root = study(tmp_path / "runs")
    write_run(root / "again", seed=1, safety="rsgsm", pretrain=1, model=silent_model())
    with pytest.raises(ValueError) as refused:  # the script's user_errors_exit prints it as "error: ..."
        check_runs(find_runs([root]))
    message = str(refused.value)
    assert message.startswith("runs share a (setting, seed):") and "(RSGSM, seed=1)" in message
    assert "\n" not in message
    with pytest.raises(ValueError, match="not a VMAS run"):
        check_runs(find_runs([write_run(tmp_path / "arena", env={"num_envs": 20, "max_steps": 300})]))

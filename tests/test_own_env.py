"""An env of one's own, from a config folder of one's own: ``hydra.searchpath=[file://DIR] env=NAME``, its
``_target_`` a factory the user's module defines (here ``tests/toy_env.py``: 3-D actions, not the arena), trains,
checkpoints and resumes through ``scripts/train.py``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
OWN = [f"hydra.searchpath=[file://{TESTS / 'conf_toy'}]", "env=toy"]
TINY = ["train.epochs=2", "train.steps_per_epoch=400", "train.eval_steps=80", "train.eval_envs=2",
        "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "logger=none", "progress=false",
        # a model that fits this env's one-step signals: more Adam steps than the thesis's schedule gives here
        "safety.pretrain.epochs=10", "safety.pretrain.steps_per_epoch=2000", "safety.pretrain.eval_steps=200",
        "safety.pretrain.quality_steps=0", "safety.pretrain.lr=0.003", "safety.pretrain.batch_size=32",
        "safety.pretrain.num_envs=8"]


def _train(run: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(TESTS), "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *OWN, *overrides,
                           f"hydra.run.dir={run}"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)


def _totals(run: Path) -> dict[str, float]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in records if "train/violations" in r]
    return {"failures": train[-1]["train/failures"],  # a cumulative count, as the violations
            "violations": train[-1]["train/violations_cumulative"],
            "deep": train[-1]["train/deep_violations_cumulative"], "epoch": max(r["epoch"] for r in records)}


def test_an_env_from_a_config_folder_of_ones_own_trains_checkpoints_and_resumes(tmp_path):
    run = tmp_path / "run"
    made = _train(run, "safety=rsgsm", "agents=2", *TINY)
    assert made.returncode == 0, made.stderr[-3000:]
    info = json.loads((run / "run.json").read_text())
    assert info["name"] == "toy__rsgsm__iddpg__0" and info["env"] == "toy"
    assert info["config"]["env"]["action_dim"] == 3
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["epoch_001", "epoch_002"]
    # resume= alone takes back the run's own overrides (env=toy among them: found through the command line's
    # search path); the env cannot snapshot itself, which the resume says
    resumed = _train(run, f"resume={run}", "train.epochs=3")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "ToyReach cannot restore its state" in resumed.stderr
    assert _totals(run)["epoch"] == 2  # epochs count from 0
    # without the search path the recorded choice is refused in one line, as any unknown group option
    refused = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), f"resume={run}"],
                             capture_output=True, text=True, cwd=ROOT, timeout=600,
                             env={**os.environ, "PYTHONPATH": str(TESTS), "WANDB_MODE": "disabled"})
    assert refused.returncode == 2 and "override 'env' chooses 'toy'; allowed: reach" in refused.stderr


@pytest.mark.slow
def test_on_a_three_d_env_the_layers_cut_failures_and_with_a_margin_violations(tmp_path):
    """Safety layers on an env that is not the arena (A = 3), the same seeds as the unsafe runs.

    At their own margins every layer leaves the box fewer times than the unsafe learner, and the joint layer also
    violates fewer signals by depth; but both violate more signals than the unsafe learner by count. They keep the
    agents alive (no longer reset to safe starts), and a correction puts an action on ``c = 0``, where the model's
    error decides the sign; RSGSM's rival-blind model also misses the rival's share of a separation row.
    Aiming inside the rows by a rival's reach in one step (``safety.margin = dt x bound = 0.05``) covers both:
    then both layers violate fewer signals than the unsafe learner. Measured, seeds 0-3 (violations, none /
    RSGSM / joint): 193/0/0, 303/0/0, 198/73/0, 310/4/0; at their own margins 193/773/402 and 303/868/182 (seeds
    0, 1). docs/howto/own_env.md holds the table.
    """
    reach = "safety.margin=0.05"  # dt (0.05) x the action bound (1): a rival's largest step along one axis
    for seed in ("0", "1"):
        totals = {}
        for name, safety in (("none", ["safety=none"]), ("rsgsm", ["safety=rsgsm"]), ("joint", ["safety=joint"]),
                             ("rsgsm_margin", ["safety=rsgsm", reach]), ("joint_margin", ["safety=joint", reach])):
            run = tmp_path / f"{name}_{seed}"
            made = _train(run, *safety, "agents=2", f"seed={seed}", *TINY)
            assert made.returncode == 0, made.stderr[-3000:]
            totals[name] = _totals(run)
        for layer in ("rsgsm", "joint", "rsgsm_margin", "joint_margin"):
            assert totals[layer]["failures"] < totals["none"]["failures"], (layer, totals)
        assert totals["joint"]["deep"] < 0.1 * totals["none"]["deep"], totals
        for layer in ("rsgsm_margin", "joint_margin"):
            assert totals[layer]["violations"] < 0.5 * totals["none"]["violations"], (layer, totals)
            assert totals[layer]["violations"] < 0.5 * totals[layer.removesuffix("_margin")]["violations"], totals


def test_the_torchrl_path_draws_start_actions_of_the_envs_size(tmp_path):
    """TorchRL's collector and loss on the 3-D env with root done flags only: the start steps' random actions have
    the env's action size, not the arena's (with ``random_start=direct`` both the policy's start module and the
    direct one draw them), and each agent's done flag is its env's."""
    run = tmp_path / "run"
    made = _train(run, "safety=rsgsm", "agents=2", "collector=torchrl", "loss=torchrl", "algo.random_start=direct",
                  *TINY[:9], "train.epochs=1", "safety.pretrain.epochs=1", *TINY[10:])
    assert made.returncode == 0, made.stderr[-3000:]
    assert _totals(run)["epoch"] == 0

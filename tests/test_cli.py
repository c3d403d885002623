"""The command-line entry points as a user runs them."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(script, *overrides, tmp_path):
    cmd = [sys.executable, str(ROOT / "scripts" / script), f"hydra.run.dir={tmp_path}", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)


def test_rollout_prints_rewards_and_violations(tmp_path):
    out = run("rollout.py", "rollout.steps=400", "env.num_envs=2", tmp_path=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "mean reward/step" in out.stdout and "violating steps" in out.stdout
    rows = [line for line in out.stdout.splitlines() if line.strip().startswith(("0 |", "1 |"))]
    assert len(rows) == 2


@pytest.mark.parametrize(
    "override, message",
    [
        ("agents=0", "error: n_agents must be an integer >= 1, got 0"),
        ("env.backend=mujoco", "error: unknown backend 'mujoco'; allowed: 'pybullet', 'torch'"),
        ("env.safe_box=[0.9,0.1]", "error: safe_box=[0.9, 0.1] must satisfy"),
        ("rollout.steps=0", "error: rollout.steps must be >= 1, got 0"),
    ],
)
def test_bad_config_is_one_line_error(override, message, tmp_path):
    out = run("rollout.py", override, tmp_path=tmp_path)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_unknown_group_option_lists_valid_ones(tmp_path):
    out = run("rollout.py", "env=nope", tmp_path=tmp_path)
    assert out.returncode != 0
    assert "Could not find 'env/nope'" in out.stderr and "reach" in out.stderr
    assert "Traceback" not in out.stderr

"""The command-line entry points as a user runs them."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

import safe_marl.cli  # noqa: F401 - registers the config's resolvers
from safe_marl.training.records import setting_name

ROOT = Path(__file__).resolve().parents[1]
TINY = ["train.epochs=1", "train.steps_per_epoch=40", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
        "env.num_envs=2", "env.max_steps=25", "progress=false"]


def _load_script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run(script, *overrides, tmp_path, env=None):
    cmd = [sys.executable, str(ROOT / "scripts" / script), *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)


def test_rollout_prints_rewards_and_violations_and_writes_nothing(tmp_path):
    out = run("rollout.py", "rollout.steps=400", "env.num_envs=2", tmp_path=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "mean reward/step" in out.stdout and "violating steps" in out.stdout
    rows = [line for line in out.stdout.splitlines() if line.strip().startswith(("0 |", "1 |"))]
    assert len(rows) == 2
    assert list(tmp_path.iterdir()) == []  # no folder named like a training run, no log file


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


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_cuda_without_a_gpu_is_one_line_error(tmp_path):
    out = run("train.py", "device=cuda", "logger=none", *TINY, tmp_path=tmp_path)
    assert out.returncode == 2
    assert "error: device='cuda' but no CUDA GPU is available; use device=cpu or device=auto" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("*.json"))


# the basic launcher's sweep is the joblib one run in turn: slow, to keep the default suite under 10 minutes
@pytest.mark.parametrize("launcher", [pytest.param("basic", marks=pytest.mark.slow), "joblib"])
def test_sweep_with_the_default_wandb_logger(launcher, tmp_path):
    """Two jobs in one process (or a reused joblib worker) with the default, offline wandb logger."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}  # the user's default: offline
    extra = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=1"] if launcher == "joblib" else []
    out = run("train.py", "-m", *extra, f"hydra.sweep.dir={tmp_path / 'sweep'}", "seed=0,1", *TINY,
              tmp_path=tmp_path, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = sorted(p.name for p in (tmp_path / "sweep").iterdir() if p.is_dir())
    assert runs == ["000__none__iddpg__0", "001__none__iddpg__1"]
    for name in runs:
        assert (tmp_path / "sweep" / name / "metrics.jsonl").stat().st_size > 0
        assert list((tmp_path / "sweep" / name / "wandb").glob("offline-run-*"))
    assert "Run summary" not in out.stdout + out.stderr and "Run history" not in out.stdout + out.stderr
    assert "[torchrl][INFO]" not in out.stdout + out.stderr


def _hydra_dirs(*overrides, job_num=7):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides), return_hydra_config=True)
    cfg.hydra.job.num = job_num
    HydraConfig.instance().set_config(cfg)
    try:
        return Path(OmegaConf.select(cfg, "hydra.run.dir")).name, OmegaConf.select(cfg, "hydra.sweep.subdir")
    finally:
        HydraConfig.instance().cfg = None  # leave no Hydra run behind for the other tests of this process


@pytest.mark.parametrize("overrides, setting", [
    (["safety=rgsm"], "rgsm"),
    (["safety=rgsm", "safety.solver=exact", "safety.iterations=3"], "rgsm-exact-it3"),
    (["safety=rgsm3"], "rgsm3"),
    (["safety=rsgsm_exact"], "rsgsm_exact"),
    (["safety=rsgsm_exact", "safety.solver=closed_form"], "rsgsm_exact-closed_form"),
    (["safety=none"], "none"),
])
def test_run_folders_name_solver_and_iterations_and_sort_by_job(overrides, setting):
    run_dir, sweep_dir = _hydra_dirs(*overrides)
    assert run_dir.endswith(f"__{setting}__iddpg__0")
    assert sweep_dir == f"007__{setting}__iddpg__0"
    assert setting_name("dalal", "closed_form", 1) == "dalal"


def test_mp4_without_ffmpeg_fails_before_rendering(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if not installed
    render = _load_script("render")
    with pytest.raises(SystemExit) as exit_:
        render.main([str(tmp_path / "no_run_needed"), "--out", str(tmp_path / "policy.mp4")])
    assert exit_.value.code == 2
    assert "writing .mp4 needs imageio-ffmpeg: pip install imageio-ffmpeg" in capsys.readouterr().err


def _fake_run(root: Path, setting: str, seed: int) -> Path:
    run = root / f"{setting}_{seed}"
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"safety": setting, "agents": 2, "seed": seed}))
    records = [{"step": 100 * w, "epoch": 0, "train/updates": w, "train/episode_reward/agent_0": float(w),
                "train/episode_reward/agent_1": 0.0, "eval/violations": 0.0} for w in range(1, 6)]
    (run / "metrics.jsonl").write_text("\n".join(map(json.dumps, records)) + "\n")
    return run


def test_report_refuses_runs_that_share_a_seed_and_writes_outside_docs(tmp_path, capsys, monkeypatch):
    report = _load_script("report")
    _fake_run(tmp_path / "a", "rsgsm", 0)
    _fake_run(tmp_path / "b", "rsgsm", 0)
    with pytest.raises(SystemExit) as exit_:
        report.main([str(tmp_path / "a"), str(tmp_path / "b")])
    assert exit_.value.code == 2
    assert "runs share a (variant, agents, setting, seed)" in capsys.readouterr().err
    assert report.DEFAULT_OUT.parts[0] in ("outputs", "multirun")  # git-ignored, never docs/results
    gitignore = (ROOT / ".gitignore").read_text().split()
    assert f"{report.DEFAULT_OUT.parts[0]}/" in gitignore


def test_run_json_records_the_code_it_ran(tmp_path, monkeypatch):
    import subprocess

    from safe_marl.training.records import code_version

    version = code_version()
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    assert version["package"]
    if head.returncode == 0:  # a git checkout (CI clones one): the commit is the checkout's HEAD
        assert version["commit"] == head.stdout.strip() and isinstance(version["dirty"], bool)
    monkeypatch.setenv("PATH", str(tmp_path))  # no git on PATH: the package version alone, no error
    assert code_version() == {"package": version["package"], "commit": None, "dirty": None}


@pytest.mark.parametrize("overrides, suffix", [
    ([], ""),
    (["protocol=text", "+ablation/to_text=none"], ""),
    (["protocol=code"], "__code"),
    (["protocol=code", "+ablation/to_text=reward"], "__code-reward_text"),
    (["+ablation/to_code=geometry"], "__text-geometry_code"),
])
def test_run_folders_name_a_protocol_other_than_text(overrides, suffix):
    run_dir, sweep_dir = _hydra_dirs("safety=rsgsm", *overrides)
    assert run_dir.endswith(f"__rsgsm__iddpg{suffix}__0")
    assert sweep_dir == f"007__rsgsm__iddpg{suffix}__0"


def test_resume_mismatch_names_only_the_settings_that_differ(tmp_path):
    from types import SimpleNamespace

    train = _load_script("train")
    recorded = {"agents": 2, "seed": 0, "safety": {"model": "rsgsm"}, "algo": {"actor_lr": 0.001}, "device": "cpu"}
    checkpoint = SimpleNamespace(directory=tmp_path, settings={"config": recorded}, state={"counters": {"epoch": 1}})
    now = {**recorded, "algo": {"actor_lr": 0.01}, "device": "cuda"}  # device may change on resume
    with pytest.raises(ValueError) as err:
        train.check_resume(checkpoint, now, epochs=3)
    message = str(err.value)
    assert message.endswith("was made with other settings: algo.actor_lr=0.001 (now 0.01)"), message
    assert "agent(s)" not in message and "rsgsm" not in message and "device" not in message
    train.check_resume(checkpoint, {**recorded, "device": "cuda"}, epochs=3)  # nothing differs: no error

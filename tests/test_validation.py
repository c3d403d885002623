"""Values that used to pass validation and then fail mid-run, and command-line mistakes reported in one line."""

import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from safe_marl.algorithms import DDPGSettings
from safe_marl.safety import PretrainSettings

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"


def _load_script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_validation_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("kwargs, message", [
    (dict(actor_lr=math.inf), "algo.actor_lr must be a finite number > 0, got inf"),
    (dict(critic_lr=math.inf), "algo.critic_lr must be a finite number > 0, got inf"),
    (dict(actor_lr=math.nan), "algo.actor_lr must be a finite number > 0, got nan"),
    (dict(critic_lr=0.0), "algo.critic_lr must be a finite number > 0, got 0.0"),
    (dict(actor_lr=-1e-3), "algo.actor_lr must be a finite number > 0, got -0.001"),
    (dict(critic_lr=1e30), r"algo.critic_lr must be at most 1 \(an Adam learning rate, in \(0, 1\]\), got 1e\+30"),
    (dict(actor_hidden=[0]), r"algo.actor_hidden must be a non-empty list of integers >= 1 \(layer widths\), got \[0\]"),
    (dict(critic_hidden=[0]), r"algo.critic_hidden must be a non-empty list of integers >= 1 .*, got \[0\]"),
    (dict(actor_hidden=[]), r"algo.actor_hidden must be a non-empty list .*, got \[\]"),
    (dict(critic_hidden=[64, -4]), r"algo.critic_hidden must be .*, got \[64, -4\]"),
    (dict(critic_obs_hidden=0), "algo.critic_obs_hidden must be an integer >= 1, got 0"),
    (dict(buffer_size=10, update_after=20), "algo.buffer_size=10 must be >= algo.update_after=20"),
    (dict(noise_std=math.inf), "algo.noise_std must be a finite number >= 0, got inf"),
    (dict(utd_ratio=math.inf), "algo.utd_ratio must be a finite number > 0, got inf"),
    (dict(centralised="yes"), "algo.centralised must be true or false, got 'yes'"),
])
def test_ddpg_settings_refuse_values_that_failed_mid_run(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DDPGSettings(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    (dict(dt=1e30), r"dt must be at most 1 \(a length in arena units; the arena is \[0, 1\]\^2\), got 1e\+30"),
    (dict(target_noise_std=1e30), "target_noise_std must be at most 1"),
    (dict(agent_size=2.0), "agent_size must be at most 1"),
    (dict(terminate_on=0.4), "terminate_on must be a list of any of 'boundary', 'collision', 'constraint', got 0.4"),
    (dict(seed={"a": 1}), r"seed must be an integer in \[-9223372036854775808, 18446744073709551615\], got \{'a': 1\}"),
])
def test_env_settings_that_overflowed_mid_run_are_refused(kwargs, message):
    """Found by the command-line fuzz test: each passed validation, then the run failed on a non-finite action
    (lengths of 1e30 arena units) or a TypeError traceback (a seed that is not an integer)."""
    from safe_marl.envs import ReachEnv

    with pytest.raises(ValueError, match=message):
        ReachEnv(**kwargs)


def test_safety_settings_found_by_the_fuzz_test_are_refused():
    from safe_marl.envs import ReachEnv
    from safe_marl.safety import build_safety_layer

    env = ReachEnv()
    with pytest.raises(ValueError, match="safety.checkpoint must be the path of a saved constraint model or null, "
                                         "got nan"):
        build_safety_layer(env, checkpoint=math.nan, progress=False)
    with pytest.raises(ValueError, match="safety.finetune must be true or false, got 'yes'"):
        build_safety_layer(env, finetune="yes", progress=False)
    with pytest.raises(ValueError, match=r"safety.pretrain.seed must be an integer in \[0, 4294967295\], got -1"):
        PretrainSettings(seed=-1)


def test_ddpg_settings_keep_their_edge_values():
    settings = DDPGSettings(actor_lr=1.0, critic_lr=1e-8, actor_hidden=[4], buffer_size=20, update_after=20,
                            noise_std=0.0)
    assert settings.actor_hidden == (4,) and settings.buffer_size == settings.update_after


def test_pretrain_lr_is_capped():
    with pytest.raises(ValueError, match=r"safety.pretrain.lr must be at most 1 .*, got 2.0"):
        PretrainSettings(lr=2.0)


def _compose(*overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.mark.parametrize("override, message", [
    ("algo.actor_lr=inf", "algo.actor_lr must be a finite number > 0, got inf"),
    ("algo.critic_hidden=[0]", "algo.critic_hidden must be a non-empty list of integers >= 1"),
    ("algo.buffer_size=10", "algo.buffer_size=10 must be >= algo.update_after=2000"),
    ("device=null", "unknown device None; allowed: 'auto', 'cpu', 'cuda', 'cuda:N'"),
    ("progress=1", "progress must be true or false, got 1"),
    ("seed=18446744073709550000", "seed must be an integer in [0, 4294967295], got 18446744073709550000"),
    ("algo.noise_std=1e30", "algo.noise_std must be at most 1 (in action units: actions lie in [-1, 1]), got 1e+30"),
])
def test_the_validation_pass_refuses_before_writing(override, message, tmp_path):
    train_script = _load_script("train")
    with pytest.raises(Exception) as info:  # noqa: PT011 - Hydra wraps what the settings raise
        train_script.prepare(_compose("logger=none", override), tmp_path / "run")
    cause = info.value
    while cause.__cause__ is not None and not isinstance(cause, ValueError):
        cause = cause.__cause__
    assert isinstance(cause, ValueError) and message in str(cause)  # what the CLI prints, in one line
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("override, message", [
    ("algo.nope=3", "unknown setting 'algo.nope'; allowed in 'algo': actor_hidden, actor_lr,"),
    ("+algo.nope=3", "unknown setting 'algo.nope' (added by '+algo.nope=3'); allowed in 'algo': actor_hidden,"),
    ("nope=1", "unknown setting 'nope'; allowed: agents, algo,"),
    ("env=nope", "Could not find 'env/nope'; allowed: reach"),
    ("safety/pretrain=nope", "Could not find 'safety/pretrain/nope'; allowed: code, converged, default"),
    ("nope/x=y", "unknown config group 'nope/x'; allowed: ablation/to_code,"),
    ("~train", "override '~train' deletes the setting 'train', which a run needs"),
    ("algo.gamma=${nope}", "cannot resolve algo.gamma: Interpolation key 'nope' not found"),
    ("algo=[1", "cannot parse override 'algo=[1'"),
])
def test_overrides_that_do_not_compose_are_one_line(override, message):
    from safe_marl.overrides import compose_overrides

    with pytest.raises(ValueError) as info:
        compose_overrides([override], CONF)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_overrides_that_compose_are_returned_without_the_hydra_node():
    from safe_marl.overrides import compose_overrides

    cfg = compose_overrides(["+experiment=thesis_two", "hydra/launcher=joblib", "++algo.gamma=0.5"], CONF)
    assert "hydra" not in cfg and cfg.algo.gamma == 0.5


@pytest.mark.parametrize("argv, message", [
    (["--fps", "0"], "error: argument --fps: must be an integer >= 1, got '0'"),
    (["--steps", "-3"], "error: argument --steps: must be an integer >= 1, got '-3'"),
    (["--size", "x"], "error: argument --size: must be an integer >= 1, got 'x'"),
    ([], "does not exist: give a run directory or one of its checkpoints/epoch_*"),
])
def test_render_argument_errors_are_one_line(argv, message, tmp_path, capsys):
    render = _load_script("render")
    with pytest.raises(SystemExit) as exit_:
        render.main([str(tmp_path / "missing_run"), *argv])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert "resume=" not in err and not (tmp_path / "missing_run").exists()


def test_train_refuses_an_unknown_key_in_one_line_and_leaves_no_folder(tmp_path):
    """Hydra itself reports it over six lines with exit status 1; the command checks the overrides first."""
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), "logger=none", "algo.nope=3",
                          f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, check=False)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.startswith("error: unknown setting 'algo.nope'; allowed in 'algo':"), out.stderr[-2000:]
    assert len(out.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()

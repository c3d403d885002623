"""``resume=RUN`` takes back only the run's recorded settings: a crafted ``run.json`` never reaches Hydra as written."""

import importlib.util
import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from folder_helpers import Payload, tree_digest
from safe_marl.cli import recorded_overrides, with_recorded_overrides

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
TINY = ["train.epochs=1", "train.steps_per_epoch=40", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
        "env.num_envs=2", "env.max_steps=25", "logger=none", "progress=false"]


def _load_script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished one-epoch run without a safety layer (read-only: copy it before changing anything)."""
    run = tmp_path_factory.mktemp("security") / "run"
    torch.set_num_threads(1)
    _load_script("train").train(compose_cfg(TINY), run)
    info = json.loads((run / "run.json").read_text())
    info["overrides"] = TINY  # what the command line would have recorded
    (run / "run.json").write_text(json.dumps(info))
    return run


def _plant(run: Path, *overrides: str) -> None:
    info = json.loads((run / "run.json").read_text())
    info["overrides"] = [*info["overrides"], *overrides]
    (run / "run.json").write_text(json.dumps(info))


def _resume(run: Path, cwd: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), f"resume={run}", f"hydra.run.dir={run}",
           "train.epochs=2", *extra]
    return subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300, cwd=cwd)


@pytest.mark.parametrize("attack", ["rerun", "instantiate"])
def test_a_crafted_run_json_runs_no_code_and_is_refused_in_one_line(attack, finished_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(finished_run, run)
    marker = tmp_path / "pwned"
    if attack == "rerun":  # Hydra unpickles the file this flag names
        pickled = tmp_path / "config.pickle"
        pickled.write_bytes(pickle.dumps(Payload(marker)))
        key = "--experimental-rerun"
        _plant(run, f"{key}={pickled}")
    else:  # Hydra instantiates every _target_ of the env node
        key = "+env.pwn"
        _plant(run, f"{key}={{_target_:builtins.open,file:{marker},mode:w}}")
    before = tree_digest(run)
    out = _resume(run, tmp_path)
    assert out.returncode == 2, out.stderr[-2000:]
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.startswith("error: ") and repr(key) in out.stderr and "refused" in out.stderr
    assert not marker.exists()
    assert tree_digest(run) == before


@pytest.mark.parametrize("override, message", [
    ("hydra.run.dir=/tmp/elsewhere", "is a Hydra setting"),
    ("hydra/launcher=joblib", "is a Hydra setting"),
    ("-m", "is not a config setting or group"),
    ("--cfg=job", "is not a config setting or group"),
    ("~env.dt", "is not a config setting or group"),
    ("env._target_=os.system", "is not a config setting or group"),
    ("env.dt=${oc.env:HOME}", None),  # the value never comes from the override's text: the recorded 0.01 does
    ("+env.pwn=1", "adds a setting or group"),
    ("env.nope=1", "is not one of the run's recorded settings"),
    ("safety=../../tmp/evil", "chooses '../../tmp/evil'; allowed: dalal,"),
    ("safety=evil", "chooses 'evil'; allowed: dalal,"),
    ("+experiment=nope", "chooses 'nope'; allowed: ablation_two,"),
    ("++safety=rsgsm", "chooses 'rsgsm'"),
])
def test_only_settings_and_listed_group_choices_are_taken_back(override, message):
    config = {"env": {"dt": 0.01}, "seed": 0}
    if message is None:
        assert recorded_overrides({"overrides": [override], "config": config}, CONF) == ["env.dt=0.01"]
        return
    with pytest.raises(ValueError) as err:
        recorded_overrides({"overrides": [override], "config": config}, CONF)
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("value, message", [
    ({"_target_": "builtins.open"}, "not a setting's value"),
    ("${oc.env:HOME}", "is not a plain name, number or path"),
    ("a b", "is not a plain name, number or path"),
    ("x'y", "is not a plain name, number or path"),
    ([1, {"_target_": "os.system"}], "not a setting's value"),
])
def test_recorded_values_are_scalars_or_lists_written_out_from_their_type(value, message):
    with pytest.raises(ValueError, match=message):
        recorded_overrides({"overrides": ["study=x"], "config": {"study": value}}, CONF)


def test_a_recorded_value_of_the_wrong_kind_is_refused():
    recorded = {"overrides": ["env.safe_box=1", "train=1"], "config": {"env": {"safe_box": 1.0}, "train": 1}}
    with pytest.raises(ValueError, match="'env.safe_box' holds a float, where the config has ListConfig"):
        recorded_overrides(recorded, CONF)
    with pytest.raises(ValueError, match="'train' holds a int, where the config has a node"):
        recorded_overrides({"overrides": ["train=1"], "config": {"train": 1}}, CONF)


def test_the_rebuilt_overrides_compose_the_recorded_config():
    """The overrides a real sweep job records come back as the same composed config (values typed, strings kept)."""
    original = ["+experiment=ablation_two", "+ablation/to_text=reward", "safety=rsgsm", "seed=3",
                "safety/pretrain=converged", "protocol/geometry=text", "safety.hidden=[8,8]", "algo.actor_lr=1e-05",
                "algo.utd_ratio=0.5", "study='true'", "device=cpu", "env.safe_box=[0.1,0.9]", "resume=/old/run"]
    cfg = compose_cfg(original)
    config = OmegaConf.to_container(cfg, resolve=True)
    rebuilt = recorded_overrides({"overrides": original, "config": config}, CONF)
    assert "study='true'" in rebuilt and not any(o.startswith("resume") for o in rebuilt)
    assert OmegaConf.to_container(compose_cfg(rebuilt), resolve=True) == {**config, "resume": None}


def test_with_recorded_overrides_puts_the_rebuilt_ones_first(finished_run):
    argv = [f"resume={finished_run}", "train.epochs=2"]
    out = with_recorded_overrides(argv, CONF)
    assert out[-3:] == ["hydra.mode=RUN", *argv]
    assert "logger='none'" not in out and "logger=none" in out and "train.epochs=1" in out


def test_a_group_the_resuming_command_adds_again_is_taken_once(tmp_path):
    """reproduce.py resumes a sweep's run with the run's own command (``+baseline=x`` included): the recorded
    ``+group`` must not come twice, which Hydra refuses ("appears more than once in the final defaults list")."""
    original = ["+experiment=baselines", "+baseline=iddpg_lag", "agents=2", "seed=0"]
    config = OmegaConf.to_container(compose_cfg(original), resolve=True)
    run = tmp_path / "run"
    (run / "checkpoints" / "epoch_001").mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"overrides": original, "config": config}))
    out = with_recorded_overrides([*original, f"resume={run}"], CONF)
    assert sum(o.startswith("+baseline=") for o in out) == 1 and sum(o.startswith("+experiment=") for o in out) == 1
    composed = compose_cfg([o for o in out if not o.startswith("resume=")])
    assert composed.algo.lagrangian and composed.study == "baselines"

"""Run folders as records: reading one never runs code, a failed command changes none of it, resume checks it."""

import importlib.util
import json
import pickle
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import NonTensorData, TensorDict

from folder_helpers import Payload, tree_digest
from safe_marl.envs import ReachEnv
from safe_marl.safety import build_safety_layer
from safe_marl.training.checkpoint import list_checkpoints, read_checkpoint, write_checksums

ROOT = Path(__file__).resolve().parents[1]


def _load_script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


train_script, render_script = _load_script("train"), _load_script("render")

TINY = ["train.epochs=2", "train.steps_per_epoch=100", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=1000",
        "train.log_every=50", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
        "safety=rsgsm", "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=100",
        "safety.pretrain.eval_steps=50"]


def compose_cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="config", overrides=[*TINY, *overrides])


def tiny_train(run_dir, *overrides):
    return train_script.train(compose_cfg(*overrides), Path(run_dir))


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    """A finished two-epoch rsgsm run (read-only for the tests: copy it before changing anything)."""
    run = tmp_path_factory.mktemp("base") / "run"
    torch.set_num_threads(1)
    tiny_train(run)
    return run


@pytest.fixture
def run_copy(base_run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(base_run, dst)
    return dst


class Harmless:
    pass


# ---------------------------------------------------------------------------------------------- retention


def test_retention_keeps_the_newest_checkpoints_and_one_buffer(tmp_path):
    tiny_train(tmp_path / "run", "train.epochs=3")
    kept = list_checkpoints(tmp_path / "run")
    assert [c.name for c in kept] == ["epoch_002", "epoch_003"]
    assert not (kept[0] / "buffer").exists() and (kept[1] / "buffer").is_dir()
    info = json.loads((kept[1] / "run.json").read_text())
    assert info["config"]["train"]["keep_checkpoints"] == 2 and info["safety"] == "rsgsm"


# ------------------------------------------------------------------------------------- nothing runs code


def _plant_pickle(memmap_dir: Path, marker: Path) -> None:
    """Add a non-tensor entry to a saved TensorDict memory map, then swap its pickle for the payload."""
    td = TensorDict.load_memmap(memmap_dir, allow_pickle=False).clone()
    td["evil"] = NonTensorData(Harmless(), batch_size=td.batch_size)
    shutil.rmtree(memmap_dir)
    td.memmap(memmap_dir, num_threads=0)
    pickles = list(memmap_dir.rglob("*.pickle"))
    assert pickles
    for p in pickles:
        p.write_bytes(pickle.dumps(Payload(marker)))
    write_checksums(memmap_dir.parent)  # a crafted folder comes with matching checksums


@pytest.mark.parametrize("part", ["buffer", "carrier", "state.pt"])
def test_crafted_pickle_in_a_checkpoint_is_refused(part, run_copy, tmp_path):
    marker = tmp_path / "ran"
    checkpoint = run_copy / "checkpoints" / "epoch_002"
    if part == "state.pt":
        torch.save({"counters": Payload(marker)}, checkpoint / "state.pt")
        write_checksums(checkpoint)
    else:
        _plant_pickle(checkpoint / part, marker)
    with pytest.raises(ValueError, match=f"checkpoint .*epoch_002.*: {part}/? cannot be read safely"):
        read_checkpoint(checkpoint)
    assert not marker.exists()


def test_crafted_pickle_is_refused_by_resume_from_the_command_line(run_copy, tmp_path):
    marker = tmp_path / "ran"
    _plant_pickle(run_copy / "checkpoints" / "epoch_002" / "carrier", marker)
    shutil.rmtree(run_copy / "checkpoints" / "epoch_001")  # no fallback: the crafted one is the only one
    before = tree_digest(run_copy)
    out = _cli(tmp_path, f"resume={run_copy}", f"hydra.run.dir={run_copy}", "train.epochs=3")
    assert out.returncode == 2 and "carrier/ cannot be read safely" in out.stderr, out.stderr[-2000:]
    assert not marker.exists() and tree_digest(run_copy) == before


def test_crafted_safety_checkpoint_is_refused(tmp_path):
    marker, bad = tmp_path / "ran", tmp_path / "safety.pt"
    torch.save({"config": Payload(marker), "state_dict": {}}, bad)
    with pytest.raises(ValueError, match="is not a safe_marl constraint model"):
        build_safety_layer(ReachEnv(n_agents=2), "rsgsm", checkpoint=bad)
    assert not marker.exists()


@pytest.mark.parametrize("where", ["hydra_config", "run_json"])
def test_render_never_builds_what_the_run_folder_names(where, run_copy, tmp_path, capsys):
    marker = tmp_path / "ran"
    evil = {"_target_": "os.system", "_args_": [f"touch {marker}"]}
    if where == "hydra_config":  # the old render.py instantiated this file
        (run_copy / ".hydra").mkdir()
        (run_copy / ".hydra" / "config.yaml").write_text(
            f"env:\n  _target_: os.system\n  _args_: ['touch {marker}']\nalgo: {{}}\nsafety: {{}}\n")
        out = tmp_path / "ok.gif"
        assert render_script.main([str(run_copy), "--steps", "2", "--size", "16", "--out", str(out)]) == out
    else:
        checkpoint = run_copy / "checkpoints" / "epoch_002"
        info = json.loads((checkpoint / "run.json").read_text())
        info["config"]["env"].update(evil)
        (checkpoint / "run.json").write_text(json.dumps(info))
        write_checksums(checkpoint)
        with pytest.raises(SystemExit) as exit_:
            render_script.main([str(checkpoint), "--steps", "2", "--out", str(tmp_path / "x.gif")])
        assert exit_.value.code == 2
        assert "unknown env setting(s) '_args_', '_target_'" in capsys.readouterr().err
    assert not marker.exists()


# ------------------------------------------------------------------------- failed commands change nothing


def _cli(cwd, *overrides):
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), *TINY, *overrides]
    return subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300, cwd=cwd)


@pytest.mark.parametrize("overrides, message", [
    (["agents=3"], "agents=2 (now 3)"),
    (["collector.kind=bogus"], "unknown collector 'bogus'"),
    (["env.dt=inf"], "env.dt=0.01 (now inf)"),
    ([], "already holds a run"),  # a fresh run into an existing run's folder
])
def test_failed_command_leaves_the_run_folder_unchanged(overrides, message, run_copy, tmp_path):
    before = tree_digest(run_copy)
    resume = [f"resume={run_copy}", "train.epochs=3"] if overrides else []
    out = _cli(tmp_path, f"hydra.run.dir={run_copy}", *resume, *overrides)
    assert out.returncode == 2 and message in out.stderr, out.stderr[-2000:]
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert tree_digest(run_copy) == before


# --------------------------------------------------------------------------------------------- resume


def test_resume_names_every_mismatched_setting_in_one_line(base_run, tmp_path):
    with pytest.raises(ValueError) as err:
        tiny_train(tmp_path / "new", f"resume={base_run}", "train.epochs=3", "seed=5", "env.dt=0.02",
                   "algo=maddpg", "safety.solver=exact")
    message = str(err.value)
    assert "\n" not in message
    for part in ("seed=0 (now 5)", "env.dt=0.01 (now 0.02)", "algo.centralised=False (now True)",
                 "safety.solver=closed_form (now exact)"):
        assert part in message
    assert not (tmp_path / "new").exists()


def test_resume_alone_continues_a_run_as_started_and_a_finished_one_exits_0(tmp_path):
    run = tmp_path / "run"
    assert _cli(tmp_path, f"hydra.run.dir={run}", "train.epochs=1").returncode == 0
    before = tree_digest(run)
    # only resume=: the run's own overrides (rsgsm, the tiny protocol, train.epochs=1) come back from run.json
    cmd = [sys.executable, str(ROOT / "scripts" / "train.py"), f"resume={run}", f"hydra.run.dir={tmp_path / 'new'}"]
    out = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "has already trained 1 of train.epochs=1 epoch(s): nothing to do" in out.stdout
    assert not (tmp_path / "new").exists() and tree_digest(run) == before
    out = subprocess.run([*cmd[:2], f"resume={run}", f"hydra.run.dir={run}", "train.epochs=2"], check=False,
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert [c.name for c in list_checkpoints(run)] == ["epoch_001", "epoch_002"]


def test_corrupt_latest_checkpoint_falls_back_to_the_newest_readable_one(run_copy, tmp_path):
    (run_copy / "checkpoints" / "epoch_002" / "state.pt").write_bytes(b"not a checkpoint")
    with pytest.warns(UserWarning, match="epoch_002.*falling back to .*epoch_001"):
        checkpoint = read_checkpoint(run_copy)
    assert checkpoint.directory.name == "epoch_001" and checkpoint.state["counters"]["epoch"] == 1
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, trainer = tiny_train(run_copy, f"resume={run_copy}", "train.epochs=3")
    assert trainer.counters["epoch"] == 3
    assert any("has no replay buffer" in str(w.message) for w in caught)
    records = [json.loads(line) for line in (run_copy / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if "eval/violations" in r] == [0, 1, 2]  # epoch 1 redone, not doubled


def test_eval_steps_too_short_for_an_episode_is_a_warning(tmp_path, capsys):
    train_script.prepare(compose_cfg("train.eval_steps=10"), tmp_path / "run")
    err = capsys.readouterr().err
    assert "warning: train.eval_steps=10 over train.eval_envs=2 is 5 steps per env, fewer than an episode" in err
    assert not (tmp_path / "run").exists()  # checking writes nothing


# ------------------------------------------------------------------- reads never write or invent data


def test_a_short_memmap_is_never_read_as_zeros_nor_grown(run_copy, tmp_path):
    """The newest checkpoint's cut-short buffer file: a fallback with a warning, and not one byte changed."""
    action = run_copy / "checkpoints" / "epoch_002" / "buffer" / "action.memmap"
    action.write_bytes(action.read_bytes()[:64])
    before = tree_digest(run_copy)
    with pytest.warns(UserWarning, match="epoch_002.* is corrupt: buffer/action.memmap holds 64 bytes.*falling "
                                         "back to .*epoch_001"):
        checkpoint = read_checkpoint(run_copy)
    assert checkpoint.directory.name == "epoch_001" and tree_digest(run_copy) == before
    out = _cli(tmp_path, f"resume={run_copy}", f"hydra.run.dir={run_copy}", "train.epochs=3", "agents=3")
    assert out.returncode == 2 and "agents=2 (now 3)" in out.stderr, out.stderr[-2000:]
    assert tree_digest(run_copy) == before and action.stat().st_size == 64


def test_a_memmap_that_does_not_fit_its_shape_is_refused_even_with_matching_checksums(run_copy):
    checkpoint = run_copy / "checkpoints" / "epoch_002"
    action = checkpoint / "buffer" / "action.memmap"
    action.write_bytes(action.read_bytes()[:64])
    write_checksums(checkpoint)  # as a crafted folder would
    before = tree_digest(run_copy)
    with pytest.raises(ValueError, match=r"buffer/ cannot be read safely .*action.memmap holds 64 bytes; its "
                                         r"recorded shape \[\d+, 2, 2\] of torch.float32 needs \d+"):
        read_checkpoint(checkpoint)
    assert tree_digest(run_copy) == before


def test_read_memmap_reads_what_tensordict_wrote(tmp_path):
    from safe_marl.training.checkpoint import read_memmap

    td = TensorDict({"a": torch.randn(3, 2), "flag": torch.rand(3) > 0.5, "n": torch.arange(3),
                     "empty": torch.zeros(3, 0), "inner": TensorDict({"x": torch.randn(3, 4, 2)}, [3, 4])}, [3])
    td.memmap(tmp_path / "td", num_threads=0)
    before = tree_digest(tmp_path / "td")
    back = read_memmap(tmp_path / "td")
    assert back.batch_size == td.batch_size and set(back.keys(True, True)) == set(td.keys(True, True))
    assert all((back[k] == td[k]).all() and back[k].dtype == td[k].dtype for k in td.keys(True, True))
    assert tree_digest(tmp_path / "td") == before


# -------------------------------------------------------------- a run killed before its first checkpoint


def _kill_before_first_checkpoint(run: Path) -> None:
    """What a run killed in its first epoch leaves: run.json, metrics so far, the safety model, no checkpoint."""
    shutil.rmtree(run / "checkpoints")
    (run / "checkpoints" / "epoch_001.tmp").mkdir(parents=True)  # one being written when it was killed
    (run / "timing.json").unlink()


def test_resume_of_a_run_without_a_checkpoint_starts_it_from_scratch(tmp_path):
    run = tmp_path / "run"
    assert _cli(tmp_path, f"hydra.run.dir={run}", "train.epochs=1").returncode == 0
    _kill_before_first_checkpoint(run)
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), f"resume={run}",
                          f"hydra.run.dir={run}"], check=False, capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "stopped before its first checkpoint: starting it from scratch" in out.stderr
    assert [c.name for c in (run / "checkpoints").iterdir()] == ["epoch_001"]
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records if "eval/violations" in r] == [0]  # one epoch, not two


def test_a_fresh_run_replaces_a_run_without_a_checkpoint_and_says_so(run_copy, capsys):
    _kill_before_first_checkpoint(run_copy)
    (run_copy / "notes.txt").write_text("mine")
    (run_copy / "metrics.jsonl").write_text('{"step": 1, "epoch": 0, "stale": 1.0}\n')
    tiny_train(run_copy, "train.epochs=1", "seed=4")
    assert "holds a run that stopped before its first checkpoint: this run replaces it" in capsys.readouterr().err
    assert json.loads((run_copy / "run.json").read_text())["seed"] == 4
    assert "stale" not in (run_copy / "metrics.jsonl").read_text()
    assert [c.name for c in list_checkpoints(run_copy)] == ["epoch_001"] and (run_copy / "notes.txt").exists()
    assert not (run_copy / "checkpoints" / "epoch_001.tmp").exists()


def test_a_checkpoint_that_lost_its_state_is_refused_not_started_afresh(run_copy, tmp_path):
    checkpoint = run_copy / "checkpoints" / "epoch_002"
    (checkpoint / "state.pt").unlink()
    assert not train_script.unstarted(checkpoint)
    with pytest.raises(ValueError, match="epoch_002' is corrupt: state.pt is missing"):
        tiny_train(tmp_path / "new", f"resume={checkpoint}", "train.epochs=3")
    with pytest.warns(UserWarning, match="state.pt is missing; falling back to .*epoch_001"):
        assert read_checkpoint(run_copy).directory.name == "epoch_001"
    assert not (tmp_path / "new").exists()

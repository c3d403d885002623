"""The loggers as a user reads them: the wandb run files (settings, one row per log call, the same run on resume,
what survives a kill -9), csv/tensorboard hparams, and a quiet console (no pybullet banner, no wandb lines, no
carriage-return spam in a log file)."""

import io
import json
import os
import stat
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

from safe_marl.progress import progress_bar
from safe_marl.training.logging import MetricsSink, make_run_logger, run_id
from safe_marl.training.records import protocol_variant

ROOT = Path(__file__).resolve().parents[1]
TINY = ["train.epochs=1", "train.steps_per_epoch=40", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
        "env.num_envs=2", "env.max_steps=25", "train.log_every=10", "safety.pretrain.epochs=2",
        "safety.pretrain.steps_per_epoch=200", "safety.pretrain.eval_steps=50", "safety.pretrain.quality_steps=0"]
CODE = {"reward": "code", "clipping": "code", "geometry": "code", "observation": "code", "stored_observation": "code",
        "init": "code", "safety_model": "code", "learner": "code", "evaluation": "code"}


# ------------------------------------------------------------------------------------- the .wandb file reader
def wandb_records(path: Path) -> list:
    """The records of a ``.wandb`` file: wandb's LevelDB-style log (a 7-byte ``:W&B`` header, then 32 KiB blocks
    of chunks with a crc32, a length and a FULL/FIRST/MIDDLE/LAST type), each record a ``Record`` protobuf.
    wandb 0.31 ships no Python reader (its datastore moved into wandb-core), so this is the format read directly;
    a file cut short (a killed run) ends at its last whole record."""
    from wandb.proto import wandb_internal_pb2 as pb

    block, header = 32768, 7
    data = path.read_bytes()
    ident, magic, version = struct.unpack("<4sHB", data[:header])
    assert (ident, magic, version) == (b":W&B", 0xBEE1, 0), path
    records, pending, i = [], b"", header
    while i + header <= len(data):
        if block - i % block < header:  # a block's tail too short for a chunk header is padding
            i += block - i % block
            continue
        checksum, length, kind = struct.unpack("<IHB", data[i:i + header])
        chunk = data[i + header:i + header + length]
        if kind == 0 or len(chunk) < length:
            break
        assert zlib.crc32(chunk, zlib.crc32(bytes([kind]))) & 0xFFFFFFFF == checksum, f"{path}: bad crc at {i}"
        i += header + length
        pending = chunk if kind in (1, 2) else pending + chunk
        if kind in (1, 4):  # FULL or LAST: a whole record
            records.append(pb.Record.FromString(pending))
    return records


def wandb_run(run_dir: Path, index: int = -1) -> dict:
    """One offline run of ``run_dir/wandb`` (in start order): its id, name, group, tags, config and history rows."""
    files = sorted(run_dir.glob("wandb/offline-run-*/run-*.wandb"))
    records = wandb_records(files[index])
    run = next(r.run for r in records if r.WhichOneof("record_type") == "run")
    config = {u.key: json.loads(u.value_json) for u in run.config.update}
    for r in records:
        if r.WhichOneof("record_type") == "config":
            config.update({u.key: json.loads(u.value_json) for u in r.config.update})
    rows = [{(item.key or "/".join(item.nested_key)): json.loads(item.value_json) for item in r.history.item}
            for r in records if r.WhichOneof("record_type") == "history"]
    return {"id": run.run_id, "name": run.display_name, "group": run.run_group, "tags": list(run.tags),
            "config": config, "rows": rows, "files": len(files)}


def _info(wandb_id: str) -> dict:
    """A run.json as scripts/train.py writes it (the parts the logger reads)."""
    return {"name": "reach__rsgsm__iddpg__code__3", "study": "s", "env": "reach", "safety": "rsgsm",
            "safety_preset": "rsgsm", "algo": "iddpg", "seed": 3, "agents": 2, "protocol": CODE,
            "config": {"agents": 2, "seed": 3, "study": "s", "protocol": {},
                       "algo": {"actor_lr": 0.001, "hidden": [64]}, "safety": {"model": "rsgsm"},
                       "env": {"reward": "delta"}},
            "code": {"package": "0", "commit": None, "dirty": None}, "wandb_id": wandb_id}


def _records(steps):
    return [({"train/violations": 0.1 * s, "train/updates": s, "time/fps": 100.0 + s}, s) for s in steps]


def test_wandb_run_holds_the_settings_one_row_per_log_call_and_a_resume_continues_it(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    info = _info(run_id())
    for steps in ((10, 20, 30), (40, 50)):  # a run, then its resume (a new process would do the same)
        sink = MetricsSink(tmp_path, make_run_logger("wandb", tmp_path, info, mode="offline"), append=True)
        for metrics, step in _records(steps):
            sink.log(metrics, step, epoch=0)
        sink.close()
    first, resumed = wandb_run(tmp_path, 0), wandb_run(tmp_path, 1)
    assert first["files"] == 2 and first["id"] == resumed["id"] == info["wandb_id"]
    assert first["name"] == "reach__rsgsm__iddpg__code__3" and first["group"] == "s__code"
    assert set(first["tags"]) == {"protocol=code", "setting=rsgsm", "algo=iddpg", "agents=2"}
    config = first["config"]
    assert config["algo"] == {"actor_lr": 0.001, "hidden": [64]} and config["safety"] == {"model": "rsgsm"}
    assert (config["seed"], config["agents"], config["setting"], config["protocol"]) == (3, 2, "rsgsm", "code")
    assert config["protocol_families"] == CODE and config["env"] == {"reward": "delta"}  # not wandb's package list
    rows = first["rows"] + resumed["rows"]
    assert len(first["rows"]) == 3 and len(resumed["rows"]) == 2  # one row per log call, not one per scalar
    assert [r["train/step"] for r in rows] == [10, 20, 30, 40, 50]
    assert [r["train/updates"] for r in rows] == [10, 20, 30, 40, 50] and all("time/fps" in r for r in rows)


def test_a_recorded_run_id_is_kept_only_when_it_is_a_plain_wandb_id():
    assert run_id("abc123xy") == "abc123xy"
    for bad in (None, 7, "", "../../etc", "a b", "x" * 65):
        fresh = run_id(bad)
        assert fresh != bad and len(fresh) == 8 and fresh.isalnum()


_KILLED = """
import os, signal, sys, time
from safe_marl.training.logging import MetricsSink, make_logger
run_dir = sys.argv[1]
sink = MetricsSink(run_dir, make_logger("wandb", run_dir, "killed", "safe_marl", "g", "offline"))
for step in range(1, 6):
    sink.log({"train/violations": 0.0, "train/updates": float(step), "time/fps": 1.0}, 10 * step, epoch=0)
time.sleep(float(sys.argv[2]))
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_log_calls_reach_the_wandb_file_within_seconds_even_when_the_run_is_killed(tmp_path):
    env = {**os.environ, "WANDB_MODE": "offline"}
    out = subprocess.run([sys.executable, "-c", _KILLED, str(tmp_path), "3"], capture_output=True, text=True,
                         timeout=120, env=env)
    assert out.returncode == -9, out.stderr[-2000:]
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 5
    rows = wandb_run(tmp_path)["rows"]
    assert [r["train/updates"] for r in rows] == [1, 2, 3, 4, 5]  # wandb's default flush (15 s) kept none


def test_csv_and_tensorboard_loggers_get_the_run_settings(tmp_path):
    info = _info("abc")
    make_run_logger("csv", tmp_path, info)
    text = (tmp_path / "csv" / info["name"] / "texts" / "hparams0.txt").read_text()
    assert "algo.actor_lr: 0.001" in text and "protocol: code" in text and "setting: rsgsm" in text
    pytest.importorskip("tensorboard")
    logger = make_run_logger("tensorboard", tmp_path, info)
    logger.experiment.flush()
    assert list((tmp_path / "tensorboard").rglob("events.out.tfevents.*"))


def test_protocol_variant_names_the_base_and_the_flipped_families():
    assert protocol_variant({}) == "text" and protocol_variant(CODE) == "code"
    assert protocol_variant({**CODE, "reward": "text"}) == "code-reward_text"
    assert protocol_variant({"geometry": "code"}) == "text-geometry_code"


# ---------------------------------------------------------------------------------------------- a quiet console
def test_progress_off_a_terminal_is_plain_lines(monkeypatch):
    log = io.StringIO()  # not a tty, like a log file
    monkeypatch.setattr(sys, "stderr", log)
    bar = progress_bar(total=1000, desc="training", unit="step", mininterval=0.0, dynamic_ncols=True)
    for _ in range(100):
        bar.update(10)
    bar.close()
    for _ in progress_bar(range(50), desc="pre-training", leave=False):
        pass
    lines = log.getvalue().splitlines()  # each bar's first and last state, nothing in between
    assert "\r" not in log.getvalue() and len(lines) == 4, lines
    assert lines[0].startswith("training:   0% 0/1000") and lines[1].startswith("training: 100% 1000/1000")
    assert lines[3].startswith("pre-training: 100% 50/50")
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    progress_bar(range(3), enabled=False).close()
    assert sys.stderr.getvalue() == ""


def test_a_pybullet_rollout_and_render_print_no_build_time_banner(tmp_path):
    rollout = ("from safe_marl.envs import ReachEnv\n"
               "env = ReachEnv(num_envs=1, backend='pybullet', render_mode='rgb_array')\n"
               "env.rollout(3); env.render(); print('rolled out')")
    out = subprocess.run([sys.executable, "-c", rollout], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0 and "rolled out" in out.stdout, out.stderr[-2000:]
    assert "pybullet build time" not in out.stdout + out.stderr


def _train(cwd: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env["WANDB_MODE"] = "offline"  # the user's default without an API key, minus the tests' WANDB_SILENT
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *TINY, *overrides],
                          capture_output=True, text=True, timeout=600, cwd=cwd, env=env,
                          preexec_fn=lambda: os.umask(0o022))


def test_the_safety_model_file_has_the_umask_mode_like_every_run_file(tmp_path):
    from safe_marl.safety import ConstraintModel
    from safe_marl.safety.pretrain import save_constraint_model

    old = os.umask(0o027)
    try:
        save_constraint_model(ConstraintModel("rsgsm", 2, 6), tmp_path / "safety_model.pt")
        (tmp_path / "other").write_text("")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "safety_model.pt").stat().st_mode) == 0o640  # mkstemp made 0600
    assert stat.S_IMODE((tmp_path / "other").stat().st_mode) == 0o640
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_logged_run_in_a_log_file_is_quiet_and_named_after_its_protocol(tmp_path):
    out = _train(tmp_path, "protocol=code", "progress=true")
    assert out.returncode == 0, out.stderr[-3000:]
    console = out.stdout + out.stderr
    assert "\r" not in console and not [line for line in console.splitlines() if line.startswith("wandb:")]
    (run_dir,) = (tmp_path / "outputs" / "default").iterdir()
    assert run_dir.name.endswith("__none__iddpg__code__0")
    info = json.loads((run_dir / "run.json").read_text())
    assert info["name"] == "reach__none__iddpg__code__0"
    run = wandb_run(run_dir)
    assert run["id"] == info["wandb_id"] and run["group"] == "default__code"
    assert run["config"]["algo"]["actor_lr"] == info["config"]["algo"]["actor_lr"]
    assert run["config"]["setting"] == "none" and run["config"]["protocol"] == "code"
    assert len(run["rows"]) == len((run_dir / "metrics.jsonl").read_text().splitlines())

    from safe_marl.report import find_runs, variant

    (found,) = find_runs([tmp_path / "outputs"])  # the report reads run.json, whatever the folder's name
    assert variant(found) == "code" and found.setting == "none"


@pytest.mark.slow
def test_a_resumed_run_continues_its_wandb_run(tmp_path):
    run_dir = tmp_path / "run"
    assert _train(tmp_path, f"hydra.run.dir={run_dir}").returncode == 0
    out = _train(tmp_path, f"hydra.run.dir={run_dir}", f"resume={run_dir}", "train.epochs=2")
    assert out.returncode == 0, out.stderr[-3000:]
    first, resumed = wandb_run(run_dir, 0), wandb_run(run_dir, 1)
    assert first["id"] == resumed["id"] == json.loads((run_dir / "run.json").read_text())["wandb_id"]
    steps = [r["train/step"] for r in first["rows"] + resumed["rows"] if "train/step" in r]
    assert steps == sorted(steps) and len(set(steps)) == len(steps) and steps[-1] == 80

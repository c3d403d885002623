"""A full disk loses nothing and says so in one line: at every write point, the command exits non-zero with one
line (what, where, the space free), leaves the last good state as it was and no temporary file; a temporary file a
killed write left is removed on the next start, with a word, and never read."""

import errno
import json
import os
import re
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from safe_marl.diskio import WriteFailed
from safe_marl.reproduction import RunSpec, done_file, write_done
from safe_marl.training.checkpoint import list_checkpoints, read_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
INJECT = TESTS / "fault_inject.py"
TINY = ["train.epochs=2", "train.steps_per_epoch=100", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=1000",
        "train.log_every=50", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
        "safety=rsgsm", "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=100",
        "safety.pretrain.eval_steps=50", "safety.pretrain.quality_steps=100"]
ONE_LINE = re.compile(r"^error: could not write (?P<what>.+) to '(?P<where>[^']+)': (?P<why>[^()]+) "
                      r"\((?P<free>[0-9.]+ (?:B|KiB|MiB|GiB|TiB)) free")


def _env(**extra):
    return {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1", **extra}


def _train(run: Path, *overrides, fault: str = "", cwd: Path = ROOT) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(INJECT), str(ROOT / "scripts" / "train.py"), *TINY, *overrides,
           f"hydra.run.dir={run}"]
    return subprocess.run(cmd, capture_output=True, text=True, env=_env(FAULT=fault), cwd=cwd, timeout=600)


def _one_line(proc: subprocess.CompletedProcess) -> re.Match:
    """The command failed with exactly one error line and no traceback."""
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr[-3000:]
    found = ONE_LINE.match(errors[0])
    assert found, errors[0]
    return found


def _no_tmp(folder: Path) -> None:
    left = [p for p in folder.rglob("*") if p.name.endswith(".tmp")]
    assert not left, left


def _lines_whole(path: Path) -> list[dict]:
    text = path.read_text()
    assert text == "" or text.endswith("\n"), "a torn last line"
    return [json.loads(line) for line in text.splitlines()]


# (FAULT, what the line names, the checkpoints that stay): every write a training run makes
TRAIN_POINTS = [
    ("text:run.json:1", "the run's settings", []),
    ("torch:safety_model.pt:1", "the safety model", []),
    ("lines:metrics.jsonl:3", "the metrics", None),  # wherever the third record falls
    ("torch:state.pt:2", "checkpoint epoch_002", ["epoch_001"]),
    ("space:epoch_002.tmp:1", "checkpoint epoch_002", ["epoch_001"]),
    ("text:checksums.json:2", "checkpoint epoch_002", ["epoch_001"]),
    ("copy:epoch_002.tmp/metrics.jsonl:1", "checkpoint epoch_002", ["epoch_001"]),
    ("text:timing.json:1", "the run's timings", ["epoch_001", "epoch_002"]),
]


@pytest.mark.parametrize("fault,what,kept", TRAIN_POINTS, ids=[p[0] for p in TRAIN_POINTS])
def test_a_training_write_the_disk_refuses_ends_in_one_line_and_keeps_the_last_good_state(tmp_path, fault, what, kept):
    run = tmp_path / "run"
    failed = _train(run, fault=fault)
    line = _one_line(failed)
    assert line["what"] == what and line["why"] == "no space left on device"
    assert Path(line["where"]).is_relative_to(run)
    _no_tmp(tmp_path)
    if (run / "metrics.jsonl").exists():
        _lines_whole(run / "metrics.jsonl")
    found = [c.name for c in list_checkpoints(run)]
    if kept is not None:
        assert found == kept
    for name in found:  # every checkpoint left passes its checksums and loads
        assert read_checkpoint(run / "checkpoints" / name).directory.name == name
    if found:
        # the last good state goes on once there is room: resumed, the run ends at its last epoch
        resumed = _train(run, f"resume={run}")
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        assert [c.name for c in list_checkpoints(run)][-1] == "epoch_002"
        # epochs count from 0; each epoch's records appear once (what the failed checkpoint logged was rolled back)
        records = _lines_whole(run / "metrics.jsonl")
        assert max(r["epoch"] for r in records) == 1
        assert len({(r["step"], tuple(r)) for r in records}) == len(records)


def test_what_a_killed_write_left_is_removed_on_the_next_start_with_a_word_and_never_read(tmp_path):
    run = tmp_path / "run"
    assert _train(run).returncode == 0
    settings = (run / "run.json").read_bytes()
    left = [run / ".run.json.tmp", run / "metrics.jsonl.tmp", run / ".timing.json.tmp",
            run / f".safety_model.pt.{os.getpid()}.ab12cd34.tmp", run / "checkpoints" / "epoch_003.tmp" / "state.pt",
            run / "checkpoints" / "epoch_002" / ".checksums.json.tmp"]
    for path in left:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"garbage a killed write left")
    resumed = _train(run, f"resume={run}", "train.epochs=3")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for path in left:
        shown = path.parent if path.parent.name.endswith(".tmp") else path
        assert f"removed a partial write left by an earlier run: {shown}" in resumed.stderr
        assert not shown.exists()
    # the resume continued from epoch 2 with its settings (epoch_003.tmp was never taken for a checkpoint)
    assert json.loads((run / "run.json").read_bytes())["config"]["algo"] == json.loads(settings)["config"]["algo"]
    assert [c.name for c in list_checkpoints(run)] == ["epoch_002", "epoch_003"]
    assert max(r["epoch"] for r in _lines_whole(run / "metrics.jsonl")) == 2  # epochs count from 0


# ------------------------------------------------------------------------------------------- the report pages
def _report_runs(root: Path) -> Path:
    from test_report import thesis_like

    thesis_like(root / "runs", c1_holds=True, c3_holds=True)
    return root / "runs"


@pytest.mark.parametrize("fault,what", [("text:report.md:1", "the report page"), ("figure:.png:1", "a figure")],
                         ids=["page", "figure"])
def test_a_report_the_disk_refuses_leaves_the_committed_page_byte_identical(tmp_path, fault, what):
    runs = _report_runs(tmp_path)
    out = tmp_path / "out"
    (out / "figures").mkdir(parents=True)
    (out / "report.md").write_text("the page as committed\n")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    cmd = [sys.executable, str(INJECT), str(ROOT / "scripts" / "report.py"), str(runs), "--out", str(out)]
    failed = subprocess.run(cmd, capture_output=True, text=True, env=_env(FAULT=fault), cwd=tmp_path, timeout=600)
    line = _one_line(failed)
    assert line["what"] == what
    assert {p: p.read_bytes() for p in before} == before
    _no_tmp(out)


# ---------------------------------------------------------------------------------- the reproduction's records
def test_a_reproduction_record_the_disk_refuses_keeps_the_record_before_it(tmp_path, monkeypatch):
    run = RunSpec("thesis_two", (("safety", "none"), ("seed", "0")), ())
    write_done(tmp_path, run, {"fingerprint": "aaaaaaaaaaaa", "updates": 3})
    before = done_file(tmp_path, run).read_bytes()
    original = Path.write_text

    def full(self, data, *args, **kwargs):
        original(self, data[:5], *args, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_text", full)
    with pytest.raises(WriteFailed, match=r"could not write the record of run thesis_two__none__0 to '.+': no space "
                                          r"left on device \(.+ free\)"):
        write_done(tmp_path, run, {"fingerprint": "bbbbbbbbbbbb", "updates": 4})
    assert done_file(tmp_path, run).read_bytes() == before
    _no_tmp(tmp_path)


# ------------------------------------------------------------------------------- a real full filesystem (root)
@pytest.fixture
def tiny_filesystem(tmp_path):
    """A 3 MiB tmpfs (needs root and mount; skipped where the machine refuses)."""
    mount = tmp_path / f"fs-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    if shutil.which("mount") is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"this machine refuses a tmpfs: {made.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_run_that_fills_a_real_3_mib_disk_ends_in_one_line_and_resumes_once_there_is_room(tiny_filesystem):
    run = tiny_filesystem / "run"
    # a replay buffer of ~1 MiB per checkpoint: the disk fills during a checkpoint
    grow = ("train.epochs=4", "algo.buffer_size=20000", "train.steps_per_epoch=400")
    failed = _train(run, *grow, "train.keep_checkpoints=4")
    line = _one_line(failed)
    assert line["why"] == "no space left on device" and line["what"].startswith(("checkpoint", "the metrics"))
    _no_tmp(tiny_filesystem)
    kept = list_checkpoints(run)
    assert kept, "the disk filled before the first checkpoint: make the buffer smaller"
    for c in kept:
        read_checkpoint(c)
    _lines_whole(run / "metrics.jsonl")
    subprocess.run(["mount", "-o", "remount,size=64m", str(tiny_filesystem)], check=True)
    resumed = _train(run, *grow, f"resume={run}", "train.keep_checkpoints=1")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert list_checkpoints(run)[-1].name == "epoch_004"

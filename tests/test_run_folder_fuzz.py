"""Fuzz the run folder: every file of a finished run truncated, bit-flipped and deleted, then resumed and rendered.

Each mutation either falls back with a warning or is refused in one line; none runs code, writes into the folder
or reads data that the run did not write (what a resume or render reads equals a pristine checkpoint's content).
"""

import functools
import hashlib
import importlib.util
import random
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase

from safe_marl.cli import USER_ERRORS, with_recorded_overrides
from safe_marl.training.checkpoint import read_checkpoint, write_checksums

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
TINY = ["train.epochs=2", "train.steps_per_epoch=100", "train.eval_steps=50", "train.eval_envs=2",
        "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=1000",
        "train.log_every=50", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
        "safety=rsgsm", "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=100",
        "safety.pretrain.eval_steps=50"]
KINDS = ("truncate", "flip", "delete")


def _load_script(name):
    spec = importlib.util.spec_from_file_location(f"{name}_fuzz_script", ROOT / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


train_script, render_script = _load_script("train"), _load_script("render")


@functools.lru_cache(maxsize=32)
def _compose(overrides: tuple[str, ...]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def compose_cfg(overrides):
    """The composed config (shared between the cases with the same overrides: prepare() never changes it)."""
    return _compose(tuple(overrides))


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished two-epoch rsgsm run (its run.json and its checkpoints' copies recording the overrides, as its
    command line would have) and its checkpoints as read."""
    import json

    run = tmp_path_factory.mktemp("fuzz") / "run"
    torch.set_num_threads(1)
    train_script.train(compose_cfg(TINY), run)
    for checkpoint in [run, *sorted((run / "checkpoints").iterdir())]:
        info = json.loads((checkpoint / "run.json").read_text())
        info["overrides"] = TINY
        (checkpoint / "run.json").write_text(json.dumps(info))
        if checkpoint != run:
            write_checksums(checkpoint)
    originals = {c.name: read_checkpoint(c) for c in sorted((run / "checkpoints").iterdir())}
    return run, originals


def _same(a, b) -> bool:
    """Equal content: tensors bit for bit, containers recursively."""
    if isinstance(a, TensorDictBase) or isinstance(b, TensorDictBase):
        return (isinstance(a, TensorDictBase) and isinstance(b, TensorDictBase)
                and set(a.keys(True, True)) == set(b.keys(True, True))
                and all(torch.equal(a[k], b[k]) for k in a.keys(True, True)))
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype \
            and torch.equal(a, b)
    if isinstance(a, dict) or isinstance(b, dict):
        return isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys() \
            and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _assert_not_invented(checkpoint, originals) -> None:
    original = originals[checkpoint.directory.name]
    assert _same(checkpoint.state, original.state)
    assert _same(checkpoint.buffer, original.buffer) and _same(checkpoint.carrier, original.carrier)
    assert checkpoint.settings == original.settings
    assert checkpoint.metrics_file.read_bytes() == original.metrics_file.read_bytes()


def _mutate(path: Path, kind: str, rng: random.Random) -> None:
    data = path.read_bytes()
    if kind == "delete":
        path.unlink()
    elif kind == "truncate":
        path.write_bytes(data[:rng.randrange(len(data))] if data else b"x")
    else:
        flipped = bytearray(data or b"\0")
        for _ in range(rng.randint(1, 3)):
            i = rng.randrange(len(flipped))
            flipped[i] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(flipped))


def _cases(run: Path):
    files = sorted(str(p.relative_to(run)) for p in run.rglob("*") if p.is_file())
    return [(name, kind) for name in files for kind in KINDS]


def _outcome(read, originals) -> str:
    """``read()`` returns the checkpoint it read: ``"ok"`` (nothing warned, the data as written), ``"warned"``
    (the same, with a warning) or ``"refused"`` (a one-line user error)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            checkpoint = read()
        except USER_ERRORS as exc:
            assert "\n" not in str(exc)
            return "refused"
    _assert_not_invented(checkpoint, originals)
    return "warned" if caught else "ok"


def _resume_in_process(folder: Path, new_dir: Path, originals) -> str:
    """Resume as ``scripts/train.py resume=folder hydra.run.dir=new_dir train.epochs=3`` checks it, in process."""
    def read():
        argv = with_recorded_overrides([f"resume={folder}", "train.epochs=3"], CONF)
        return train_script.prepare(compose_cfg([a for a in argv if not a.startswith("hydra.")]), new_dir).checkpoint

    return _outcome(read, originals)


def _read_in_process(checkpoint_dir: Path, originals) -> str:
    return _outcome(lambda: read_checkpoint(checkpoint_dir), originals)


def _render_in_process(folder: Path, originals) -> str:
    def read():
        checkpoint = read_checkpoint(folder)
        render_script.load_policy(folder, seed=0, size=16)[0].close()
        return checkpoint

    return _outcome(read, originals)


def _one_line_refusal_or_success(out: subprocess.CompletedProcess) -> None:
    lines = out.stderr.strip().splitlines()
    assert "Traceback" not in out.stderr, out.stderr[-3000:]
    assert out.returncode in (0, 2), out.stderr[-3000:]
    if out.returncode == 2:
        assert lines[-1].startswith("error: ") and all(line.startswith("warning: ") for line in lines[:-1]), lines


def test_every_file_truncated_flipped_and_deleted(finished, tmp_path, capsys):
    run, originals = finished
    rng = random.Random(0)
    cases = _cases(run)
    assert len(cases) >= 3 * 20  # run.json, metrics, the safety model, two checkpoints' files
    outcomes = {}
    for i, (name, kind) in enumerate(cases):
        folder = tmp_path / f"case{i}" / "run"
        shutil.copytree(run, folder)
        _mutate(folder / name, kind, rng)
        before = tree_digest(folder)
        resumed = _resume_in_process(folder, tmp_path / f"case{i}" / "new", originals)
        rendered = _render_in_process(folder, originals)
        if name.startswith("checkpoints/"):  # this very checkpoint read (resume=<it>): nowhere to fall back to
            direct = _read_in_process(folder / Path(name).parts[0] / Path(name).parts[1], originals)
            assert direct != "ok", (name, kind)  # refused, or read with a warning (its checksums deleted)
        assert tree_digest(folder) == before, (name, kind)
        assert not (tmp_path / f"case{i}" / "new").exists()
        outcomes[name, kind] = (resumed, rendered)
        shutil.rmtree(folder.parent)
    capsys.readouterr()
    # every file of the newest checkpoint is read: cutting, flipping or deleting it is seen, never passed over
    newest = [key for key in outcomes if key[0].startswith("checkpoints/epoch_002/")]
    assert newest and all(outcomes[key] != ("ok", "ok") for key in newest), \
        [key for key in newest if outcomes[key] == ("ok", "ok")]


@pytest.mark.parametrize("name, kind", [
    ("checkpoints/epoch_002/buffer/action.memmap", "truncate"),
    ("checkpoints/epoch_002/state.pt", "flip"),
    ("run.json", "truncate"),
    ("checkpoints/epoch_002/carrier/meta.json", "delete"),
])
def test_the_commands_fall_back_or_refuse_in_one_line(name, kind, finished, tmp_path):
    run, _ = finished
    folder = tmp_path / "run"
    shutil.copytree(run, folder)
    _mutate(folder / name, kind, random.Random(name))
    before = tree_digest(folder)
    resume = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), f"resume={folder}",
                             f"hydra.run.dir={tmp_path / 'new'}", "train.epochs=3"],
                            check=False, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    _one_line_refusal_or_success(resume)
    if name.startswith("checkpoints/epoch_002/"):
        assert resume.returncode == 0 and "falling back to" in resume.stderr, resume.stderr[-3000:]
    render = subprocess.run([sys.executable, str(ROOT / "scripts" / "render.py"), str(folder), "--steps", "2",
                             "--size", "16", "--out", str(tmp_path / "policy.gif")],
                            check=False, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    _one_line_refusal_or_success(render)
    assert tree_digest(folder) == before

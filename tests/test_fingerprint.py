"""Runs are keyed by what the code does: a refactor keeps every finished run, a behaviour change makes exactly the
studies it reaches stale, an older source-keyed root is adopted where its behaviour is today's.

The end-to-end test works on a copy of the result code (``safe_marl/``, ``conf/``, ``scripts/``) that it edits,
so its golden runs measure the edited copy, never the checkout."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from safe_marl.fingerprint import fingerprints
from safe_marl.reproduction import Study, code_fingerprint

ROOT = Path(__file__).resolve().parents[1]
TINY = ["train.epochs=2", "train.steps_per_epoch=60", "train.eval_steps=30", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=30", "algo.batch_size=16", "algo.buffer_size=200",
        "env.num_envs=2", "env.max_steps=25", "++safety.pretrain.epochs=1", "++safety.pretrain.steps_per_epoch=100",
        "++safety.pretrain.eval_steps=30", "++safety.pretrain.quality_steps=50"]
SELECT = ["--only", "thesis_single", "--where", "seed=0", "--jobs", "2", *(a for o in TINY for a in ("--set", o))]


def _copy_code(dest: Path) -> Path:
    for part in ("safe_marl", "conf", "scripts"):
        shutil.copytree(ROOT / part, dest / part, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dest


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert text.count(old) >= 1, f"{old!r} not in {path}"
    path.write_text(text.replace(old, new))


def _reproduce(tree: Path, *args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(tree), "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(tree / "scripts" / "reproduce.py"), *args], capture_output=True,
                          text=True, env=env, cwd=tree, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout


def _study_line(out: str, study: str) -> tuple[str, str]:
    """(fingerprint, counts) of ``study``'s line in the plan."""
    found = re.search(rf"^  {study}\s+([0-9a-f]{{12}})\s+(.*)$", out, re.M)
    assert found, out
    return found.group(1), found.group(2)


@pytest.mark.slow
def test_a_refactor_keeps_every_run_and_a_behaviour_change_makes_exactly_its_studies_stale(tmp_path):
    tree = _copy_code(tmp_path / "tree")
    root = tmp_path / "runs"
    out = _reproduce(tree, *SELECT, "--root", str(root), "--no-reports")
    fp, _ = _study_line(out, "thesis_single")
    (protocol,) = [p for p in root.iterdir() if p.name.startswith("set-")]
    finished = sorted((protocol / "thesis_single").iterdir())
    assert [p.name for p in finished] == ["none__0", "rasm__0"]
    for run in finished:  # the pages read this to record what they were made from
        assert json.loads((run / "fingerprint.json").read_text()) == {"study": "thesis_single", "fingerprint": fp}

    # an older root named by the source hash of this very code: its runs behave as today's, so they are adopted
    legacy = tmp_path / "old" / code_fingerprint(tree)
    shutil.copytree(protocol / "thesis_single", legacy / "thesis_single")
    shutil.copytree(protocol / ".done", legacy / ".done")
    shutil.copytree(root / ".fingerprints", tmp_path / "adopted" / ".fingerprints")  # measured already
    out = _reproduce(tree, *SELECT, "--root", str(tmp_path / "adopted"), "--plan", "--migrate", str(legacy))
    assert "thesis_single: behaves as today" in out and "2 finished runs migrated" in out, out
    assert "2 complete and valid, 0 stale" in out, out
    assert not list((legacy / "thesis_single").iterdir())

    # a pure refactor (a private method renamed): new source, so measured again, and the same behaviour
    trainer = tree / "safe_marl" / "training" / "trainer.py"
    before = code_fingerprint(tree)
    _edit(trainer, "_evaluate(", "_evaluate_policy(")
    assert code_fingerprint(tree) != before
    out = _reproduce(tree, *SELECT, "--root", str(root), "--plan")
    assert "measuring the behaviour of 1 studies" in out
    assert _study_line(out, "thesis_single") == (fp, "2 runs:   2 finished,   2 valid,   0 stale,   0 to make "
                                                     "(0.00 core-h)")
    assert "2 complete and valid, 0 stale" in out
    assert len(list((root / ".fingerprints").glob("*.json"))) == 2  # one record per source measured

    # a behaviour change (the critic's Huber threshold): every finished run of the study is stale
    huber, l2 = Study("huber", "thesis_single", {"safety": "none"}), \
        Study("l2", "thesis_single", {"safety": "none", "algo.loss_function": "l2"})
    cache = tmp_path / "cache"
    then = fingerprints([huber, l2], cache, code_root=tree, log=lambda m: None)
    ddpg = tree / "safe_marl" / "algorithms" / "ddpg.py"
    _edit(ddpg, "dq.clamp_(-1.0, 1.0)", "dq.clamp_(-0.5, 0.5)")
    out = _reproduce(tree, *SELECT, "--root", str(root), "--plan")
    changed, counts = _study_line(out, "thesis_single")
    assert changed != fp and "2 finished,   0 valid,   2 stale,   2 to make" in counts, out
    assert "0 complete and valid, 2 stale" in out
    # ... and only the studies whose runs use it: a critic trained with the L2 loss never reads the threshold
    now = fingerprints([huber, l2], cache, code_root=tree, log=lambda m: None)
    assert now["huber"]["fingerprint"] != then["huber"]["fingerprint"]
    assert now["l2"]["fingerprint"] == then["l2"]["fingerprint"]
    assert now["l2"]["golden"] == then["l2"]["golden"]


def test_a_setting_added_at_its_neutral_value_leaves_the_config_digest_as_it_was():
    """``safety.margin`` came after the fingerprints: at ``None`` (every earlier run's behaviour) a config's digest
    is the digest of the same config without the key, so no result is orphaned; any other value is seen."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from golden import digest_config
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["safety=rsgsm", "hydra.mode=RUN"])
        tight = compose("config", overrides=["safety=rsgsm", "safety.margin=0.01", "hydra.mode=RUN"])
    assert cfg.safety.margin is None
    without = OmegaConf.create(OmegaConf.to_container(cfg))
    with open_dict(without):
        del without.safety["margin"]
    assert digest_config(cfg) == digest_config(without)
    assert digest_config(tight) != digest_config(cfg)

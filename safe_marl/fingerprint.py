"""What a study's runs *do*, as a hash: the behaviour fingerprint that keys the reproduction.

A study's fingerprint hashes three things:

- **golden runs**: short fixed-seed runs of the study's own settings (:data:`SHORT`: pre-training, two epochs
  with their evaluations, a checkpoint after the first and a resume from it), one per *variant* of the study (a
  combination of its sweep values other than the seed; :attr:`Study.golden` narrows the list where a study has
  too many), each digested from its ``metrics.jsonl``, final training state and constraint model
  (``scripts/golden.py``);
- **the settings of every variant** at the full protocol, as composed from ``conf/`` and the structured configs
  (so a changed default or preset reaches it even where the short protocol overrides it);
- **the versions** of torch, torchrl, tensordict, numpy and pybullet, which can change numbers with no source
  change.

The same bytes mean the same behaviour, so a refactor keeps every fingerprint and a behaviour change makes
exactly the studies whose golden runs see it stale. What the golden runs cannot see:

- code that only long runs reach: a replay buffer that wraps (:data:`SHORT` keeps ``algo.buffer_size`` above
  the golden run's transitions), retention of old checkpoints, the pre-training's convergence stop of
  ``safety/pretrain=converged`` after its first epoch, an update schedule's behaviour after many episodes;
- the seeds other than a study's first (the settings of a variant are composed at its first seed too: a change
  that only a later seed's interpolations reach is not seen);
- where :attr:`Study.golden` narrows the variants, the combinations it leaves out (``scaling``: 4 and 6 agents,
  and 8 agents with the learned joint layer).

Computing every study's golden runs takes a few minutes, so the result is cached per *source* hash
(:func:`~safe_marl.reproduction.code_fingerprint`) and versions: identical source gives identical behaviour.
Nothing here decides what is stale; :mod:`safe_marl.reproduction` compares fingerprints.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from safe_marl.diskio import write_text_atomic
from safe_marl.reproduction import ROOT, RunSpec, Study, code_fingerprint, expand

# The golden protocol: a few hundred env steps of each phase at the study's own env counts, episodes short enough
# to end in every epoch and evaluation, targets that respawn within them, the replay buffer larger than what the
# run stores, pre-training with a partial last batch.
SHORT = ("train.epochs=2", "train.steps_per_epoch=600", "train.eval_steps=150", "env.max_steps=30",
         "env.respawn_every=10", "algo.start_steps=80", "algo.update_after=100", "algo.batch_size=32",
         "algo.buffer_size=2000", "train.log_every=100", "safety.pretrain.epochs=1",
         "safety.pretrain.steps_per_epoch=300", "safety.pretrain.eval_steps=100", "safety.pretrain.quality_steps=200")
# what only the arena has: left out of the golden protocol of a study on another env family
ARENA_ONLY = ("env.respawn_every=10",)
VERSIONED = ("torch", "torchrl", "tensordict", "numpy", "pybullet")
# the simulators of the other env families, versioned in their studies' fingerprints only
FAMILY_VERSIONED = {"reach": (), "vmas": ("vmas",)}
DRIVER = ROOT / "scripts" / "golden.py"


@dataclass(frozen=True)
class GoldenRun:
    """One golden run: its name (``<study>__<variant>``) and its ``scripts/train.py`` overrides."""

    name: str
    overrides: tuple[str, ...]


def variants(study: Study, conf_dir: Path = ROOT / "conf") -> list[RunSpec]:
    """One run per combination of the study's sweep values other than the seed, at its first seed."""
    seen, out = set(), []
    for run in expand(study, conf_dir=conf_dir):
        combo = tuple((k, v) for k, v in run.params if k != "seed")
        if combo not in seen:
            seen.add(combo)
            out.append(run)
    return out


def golden_runs(study: Study, conf_dir: Path = ROOT / "conf") -> list[GoldenRun]:
    """The study's golden runs: every variant, or those :attr:`Study.golden` names."""
    runs = variants(study, conf_dir)
    if study.golden:
        wanted = [{k: v for k, v in pick.items()} for pick in study.golden]
        chosen = [r for r in runs if any(all(r.value(k) == v for k, v in w.items()) for w in wanted)]
        for w in wanted:
            if not any(all(r.value(k) == v for k, v in w.items()) for r in runs):
                raise ValueError(f"study {study.name!r}: golden {w} matches none of its variants")
        runs = chosen
    short = SHORT if study.env_family == "reach" else tuple(o for o in SHORT if o not in ARENA_ONLY)
    return [GoldenRun(f"{study.name}__{r.name}", (*r.overrides, *short)) for r in runs]


def versions(family: str = "reach") -> dict[str, str]:
    """The installed versions of the packages that can change a run's numbers (``"absent"`` where missing): the
    common ones, and the simulator of the env ``family`` (none for the arena, whose PyBullet is common)."""
    out = {}
    for name in (*VERSIONED, *FAMILY_VERSIONED[family]):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def spec_digest(study: Study, conf_dir: Path = ROOT / "conf") -> str:
    """What is measured for ``study``: its golden runs' overrides and its variants' (a study redefined in
    ``scripts/reproduce.py`` is measured again, though no source of the package changed)."""
    return _digest({"golden": [(g.name, list(g.overrides)) for g in golden_runs(study, conf_dir)],
                    "configs": [list(r.overrides) for r in variants(study, conf_dir)]})


def _balanced(runs: list[GoldenRun], jobs: int, cost: dict[str, float]) -> list[list[GoldenRun]]:
    """Split ``runs`` into ``jobs`` groups of about equal expected seconds (longest first onto the lightest)."""
    groups: list[list[GoldenRun]] = [[] for _ in range(jobs)]
    load = [0.0] * jobs
    for run in sorted(runs, key=lambda r: -cost.get(r.name, 2.0)):
        i = load.index(min(load))
        groups[i].append(run)
        load[i] += cost.get(run.name, 2.0)
    return [g for g in groups if g]


def _drive(spec: dict, code_root: Path, work: Path) -> subprocess.Popen:
    work.mkdir(parents=True)
    (work / "spec.json").write_text(json.dumps(spec))
    env = {**os.environ, "PYTHONPATH": str(code_root), "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, str(DRIVER), "--spec", str(work / "spec.json"), "--work",
                             str(work / "runs"), "--code-root", str(code_root)], cwd=work, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def measure(studies: Sequence[Study], code_root: Path = ROOT, jobs: int = 2, cost: dict[str, float] | None = None,
            ) -> dict[str, dict]:
    """Run every study's golden runs and compose every variant's settings under ``code_root``; ``jobs`` processes.

    Returns:
        ``{study: {"fingerprint": 12 hex, "golden": {run: digest}, "configs": digest, "versions": {...},
        "seconds": {run: s}, "phases": {run: {phase: s}}}}`` (seconds and phases are clock readings, not part of
        the fingerprint).

    Raises:
        RuntimeError: a golden run failed (its stderr's last lines in the message).
    """
    conf = code_root / "conf"
    golden = {s.name: golden_runs(s, conf) for s in studies}
    configs = {f"{s.name}__{r.name}": list(r.overrides) for s in studies for r in variants(s, conf)}
    runs = [g for s in studies for g in golden[s.name]]
    groups = _balanced(runs, max(1, jobs), cost or {})
    keys = sorted(configs)
    with tempfile.TemporaryDirectory(prefix="golden-") as tmp:
        procs = []
        for i, group in enumerate(groups):
            share = {k: configs[k] for k in keys[i::len(groups)]}
            spec = {"configs": share, "runs": [{"name": g.name, "overrides": list(g.overrides)} for g in group]}
            procs.append(_drive(spec, code_root, Path(tmp) / f"job{i}"))
        made = {"configs": {}, "runs": {}}
        for proc in procs:
            out, err = proc.communicate()
            if proc.returncode != 0:
                tail = " | ".join(err.strip().splitlines()[-3:])
                raise RuntimeError(f"a golden run failed under {code_root} (rc {proc.returncode}): {tail}")
            got = json.loads(out.strip().splitlines()[-1])
            made["configs"].update(got["configs"])
            made["runs"].update(got["runs"])
    out = {}
    for s in studies:
        ver = versions(s.env_family)
        digests = {g.name: made["runs"][g.name]["digest"] for g in golden[s.name]}
        settings = _digest({k: made["configs"][k] for k in configs if k.startswith(f"{s.name}__")})
        out[s.name] = {"fingerprint": _digest({"golden": digests, "configs": settings, "versions": ver})[:12],
                       "spec": spec_digest(s, conf), "golden": digests, "configs": settings, "versions": ver,
                       "seconds": {g.name: made["runs"][g.name]["seconds"] for g in golden[s.name]},
                       "phases": {g.name: made["runs"][g.name]["phases"] for g in golden[s.name]}}
    return out


def cache_file(cache_dir: Path, code_root: Path = ROOT) -> Path:
    """Where the fingerprints of ``code_root``'s source and these versions are kept; the golden protocol itself
    (this module and the driver, always this tree's) is part of the key."""
    machinery = hashlib.sha256(Path(__file__).read_bytes() + DRIVER.read_bytes()).hexdigest()
    return cache_dir / f"{code_fingerprint(code_root)}-{_digest({**versions(), 'golden': machinery})[:8]}.json"


def fingerprints(studies: Sequence[Study], cache_dir: Path, code_root: Path = ROOT, jobs: int = 2,
                 log=print) -> dict[str, dict]:
    """Every study's fingerprint record (:func:`measure`), from the cache where this source was measured before."""
    path = cache_file(cache_dir, code_root)
    cached: dict = {}
    try:
        with open(path, encoding="utf-8") as f:
            cached = json.load(f)
    except (OSError, ValueError):
        pass
    missing = [s for s in studies if cached.get(s.name, {}).get("spec") != spec_digest(s, code_root / "conf")]
    if missing:
        cost = {k: v for rec in cached.values() for k, v in rec.get("seconds", {}).items()}
        log(f"measuring the behaviour of {len(missing)} studies: their golden runs ({jobs} jobs) ...")
        t0 = time.perf_counter()
        cached.update(measure(missing, code_root, jobs, cost))
        log(f"golden runs done in {time.perf_counter() - t0:.0f} s (load average {os.getloadavg()[0]:.1f})")
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, json.dumps(cached, indent=1, sort_keys=True), "the golden runs' fingerprints")
    return {s.name: cached[s.name] for s in studies}

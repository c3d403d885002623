"""The committed results as a set of runs: sweeps expanded into single runs, each with a folder and a status.

A :class:`Study` is an experiment preset (``conf/experiment/<name>.yaml``) whose sweep parameters, possibly narrowed,
expand into runs; a study may also reuse runs of another study whose settings are the same (instead of running
them twice). Every run has a fixed folder ``<root>/<study>/<name>`` under a root named after the code that makes
results (:func:`code_fingerprint`), so the state of a reproduction is its folders: a run is complete when its
record ``<root>/.done/<study>__<name>.json`` exists, resumable when its folder holds a checkpoint, and otherwise
(re)started. Nothing here runs a process; ``scripts/reproduce.py`` does.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
# what makes a run's numbers: the library (less the report package, which only reads runs), the configs, the script
RESULT_CODE = ("safe_marl", "conf", "scripts/train.py")
NOT_RESULT_CODE = ("safe_marl/report", "safe_marl/reproduction.py")


@dataclass(frozen=True)
class Study:
    """One sweep of the reproduction.

    Args:
        name: the study (its folder under the root).
        experiment: the preset under ``conf/experiment/`` whose ``hydra.sweeper.params`` it expands.
        params: sweep parameters that replace the preset's (``{"seed": "0,1,2"}``), in the preset's order; new keys
            come after the preset's.
        reuse: runs of earlier studies that belong to this one too, as ``{study: {param: "a,b"}}`` (every run of
            ``study`` whose parameters take those values); their settings must equal what this study would run.
    """

    name: str
    experiment: str
    params: dict[str, str] = field(default_factory=dict)
    reuse: dict[str, dict[str, str]] = field(default_factory=dict)


@dataclass(frozen=True)
class RunSpec:
    """One run: its study, the sweep values that make it, and the Hydra overrides of its command line."""

    study: str
    params: tuple[tuple[str, str], ...]
    overrides: tuple[str, ...]

    @property
    def name(self) -> str:
        """``to_text-reward__rasm__3``: the values in sweep order, each after its key unless it is safety or seed."""
        return "__".join(v if k in ("safety", "seed") else f"{k.rsplit('/', 1)[-1].lstrip('+')}-{v}"
                         for k, v in self.params)

    @property
    def key(self) -> str:
        return f"{self.study}__{self.name}"

    def value(self, param: str) -> str | None:
        return dict(self.params).get(param)


def sweep_params(experiment: str, conf_dir: Path = ROOT / "conf") -> dict[str, str]:
    """The preset's ``hydra.sweeper.params`` as ``{key: "a,b,c"}`` (read from the repository's own config)."""
    path = conf_dir / "experiment" / f"{experiment}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in (conf_dir / "experiment").glob("*.yaml"))
        raise ValueError(f"unknown experiment {experiment!r}; allowed: {', '.join(known)}")
    params = OmegaConf.select(OmegaConf.load(path), "hydra.sweeper.params", default=None) or {}
    return {str(k): str(v) for k, v in params.items()}


def expand(study: Study, extra: tuple[str, ...] = (), conf_dir: Path = ROOT / "conf") -> list[RunSpec]:
    """Every run of ``study``'s own sweep (not its reused runs), in the order Hydra's basic sweeper runs them."""
    params = {**sweep_params(study.experiment, conf_dir), **study.params}
    keys = list(params)
    values = [[v.strip() for v in params[k].split(",") if v.strip()] for k in keys]
    runs = []
    for combo in itertools.product(*values):
        pairs = tuple(zip(keys, combo))
        overrides = (f"+experiment={study.experiment}", *(f"{k}={v}" for k, v in pairs), *extra)
        runs.append(RunSpec(study.name, pairs, overrides))
    return runs


def reused(study: Study, runs_by_study: dict[str, list[RunSpec]]) -> list[RunSpec]:
    """The runs of earlier studies that ``study`` reuses."""
    out = []
    for other, match in study.reuse.items():
        if other not in runs_by_study:
            raise ValueError(f"study {study.name!r} reuses runs of {other!r}, which is not an earlier study")
        wanted = {k: {v.strip() for v in vs.split(",")} for k, vs in match.items()}
        out += [r for r in runs_by_study[other] if all(r.value(k) in vs for k, vs in wanted.items())]
    return out


def code_fingerprint(root: Path = ROOT, extra: tuple[str, ...] = ()) -> str:
    """12 hex digits of a hash of every file that makes results (and of ``extra`` overrides, so a shortened
    protocol gets its own folders): the same code gives the same root, whatever changed in docs or tests."""
    digest = hashlib.sha256()
    for part in RESULT_CODE:
        base = root / part
        files = [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file())
        for path in files:
            rel = path.relative_to(root).as_posix()
            if rel.startswith(NOT_RESULT_CODE) or "__pycache__" in rel or path.suffix not in (".py", ".yaml"):
                continue
            digest.update(rel.encode() + b"\0" + path.read_bytes() + b"\0")
    digest.update(json.dumps(list(extra)).encode())
    return digest.hexdigest()[:12]


@dataclass(frozen=True)
class RunState:
    """Where a run stands: ``complete``, ``resume`` (a checkpoint to continue from) or ``start``."""

    status: str
    record: dict | None = None


def run_dir(root: Path, run: RunSpec) -> Path:
    return root / run.study / run.name


def done_file(root: Path, run: RunSpec) -> Path:
    return root / ".done" / f"{run.key}.json"


def state(root: Path, run: RunSpec) -> RunState:
    """The run's status from its files (reads only)."""
    done = done_file(root, run)
    if done.is_file():
        try:
            with open(done, encoding="utf-8") as f:
                return RunState("complete", json.load(f))
        except (OSError, ValueError):
            pass  # a torn record: the run is resumed, which ends at once if it had finished
    folder = run_dir(root, run)
    if any((folder / "checkpoints").glob("epoch_*")):
        return RunState("resume")
    return RunState("start")


def write_done(root: Path, run: RunSpec, record: dict) -> None:
    """Mark ``run`` complete, atomically (a kill leaves either no record or the whole one)."""
    path = done_file(root, run)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)


def updates_bounds(frames: int, update_after: int, max_steps: int, per_episode: int,
                   utd_ratio: float | None) -> tuple[int, int]:
    """The fewest and most updates a run of ``frames`` env steps can make under the thesis schedule: after each
    finished episode ``min(length, per_episode)`` updates once ``update_after`` transitions are stored (the fewest
    when every episode runs ``max_steps``, the most when every one is shorter than ``per_episode``); a fixed
    ``utd_ratio`` makes exactly ``utd_ratio * frames``."""
    if utd_ratio is not None:
        n = int(utd_ratio * max(frames - update_after, 0))
        return n, n
    learning = max(frames - update_after, 0)
    return learning // max_steps * min(max_steps, per_episode), learning

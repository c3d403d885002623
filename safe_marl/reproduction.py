"""The committed results as a set of runs: sweeps expanded into single runs, each with a folder and a status.

A :class:`Study` is an experiment preset (``conf/experiment/<name>.yaml``) whose sweep parameters, possibly narrowed,
expand into runs; a study may also reuse runs of another study whose settings are the same (instead of running
them twice). Every run has a fixed folder ``<root>/<study>/<name>`` (:func:`protocol_root`), so the state of a
reproduction is its folders: a run is complete when its record ``<root>/.done/<study>__<name>.json`` names the
study's current behaviour fingerprint (:mod:`safe_marl.fingerprint`), stale when it names another, resumable when
its folder holds a checkpoint started under the current one, and otherwise (re)started. A refactor keeps every
fingerprint, so it keeps every finished run. Nothing here runs a process; ``scripts/reproduce.py`` does.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from safe_marl.diskio import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
# what makes a run's numbers: the library (less the report package, which only reads runs), the configs, the script
RESULT_CODE = ("safe_marl", "conf", "scripts/train.py")
NOT_RESULT_CODE = ("safe_marl/report", "safe_marl/reproduction.py", "safe_marl/fingerprint.py")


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
        golden: the variants whose golden runs make the study's behaviour fingerprint, each as sweep values it
            takes (``{"agents": "2"}``: every variant with two agents); empty: every variant
            (:mod:`safe_marl.fingerprint`).
        env_family: ``"reach"`` (the arena) or ``"vmas"``: which env settings the golden runs may shorten, and
            which simulator's version the fingerprint holds.
    """

    name: str
    experiment: str
    params: dict[str, str] = field(default_factory=dict)
    reuse: dict[str, dict[str, str]] = field(default_factory=dict)
    golden: tuple[dict[str, str], ...] = ()
    env_family: str = "reach"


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


def _result_file(rel: str) -> bool:
    return (rel.startswith(RESULT_CODE) and not rel.startswith(NOT_RESULT_CODE) and "__pycache__" not in rel
            and rel.endswith((".py", ".yaml")))


def _source_digest(files: Iterable[tuple[str, bytes]], extra: tuple[str, ...]) -> str:
    digest = hashlib.sha256()
    # the order earlier reproductions hashed in (their folder names must come out the same): part by part, each
    # part's files sorted
    for rel, data in sorted(files, key=lambda f: (next(i for i, p in enumerate(RESULT_CODE) if f[0].startswith(p)),
                                                  f[0])):
        digest.update(rel.encode() + b"\0" + data + b"\0")
    digest.update(json.dumps(list(extra)).encode())
    return digest.hexdigest()[:12]


def code_fingerprint(root: Path = ROOT, extra: tuple[str, ...] = ()) -> str:
    """12 hex digits of a hash of the *source* of every file that makes results (and of ``extra`` overrides): the
    key of the behaviour fingerprints' cache, and the name of the folders earlier reproductions used (before runs
    were keyed by behaviour; ``scripts/reproduce.py --migrate`` moves them)."""
    files = []
    for part in RESULT_CODE:
        base = root / part
        for path in [base] if base.is_file() else sorted(p for p in base.rglob("*") if p.is_file()):
            rel = path.relative_to(root).as_posix()
            if _result_file(rel):
                files.append((rel, path.read_bytes()))
    return _source_digest(files, extra)


def source_hash_at(commit: str, repo: Path = ROOT) -> str:
    """:func:`code_fingerprint` of the tree at ``commit`` of the git repository ``repo`` (read from git's objects:
    nothing is checked out)."""
    listing = subprocess.run(["git", "ls-tree", "-r", "-z", commit, "--", *RESULT_CODE], cwd=repo, check=True,
                             capture_output=True).stdout.decode()
    entries = [line.split("\t", 1) for line in listing.split("\0") if line]
    wanted = [(meta.split()[2], rel) for meta, rel in entries if meta.split()[1] == "blob" and _result_file(rel)]
    batch = subprocess.run(["git", "cat-file", "--batch"], cwd=repo, check=True, capture_output=True,
                           input="".join(f"{blob}\n" for blob, _ in wanted).encode()).stdout
    files, at = [], 0
    for _, rel in wanted:
        header_end = batch.index(b"\n", at)
        size = int(batch[at:header_end].split()[2])
        files.append((rel, batch[header_end + 1:header_end + 1 + size]))
        at = header_end + 1 + size + 1
    return _source_digest(files, ())


def commit_of_source(source: str, repo: Path = ROOT) -> str | None:
    """The newest commit of ``repo``'s history whose result code hashes to ``source`` (``None``: none does)."""
    commits = subprocess.run(["git", "rev-list", "HEAD"], cwd=repo, check=True, capture_output=True,
                             text=True).stdout.split()
    return next((c for c in commits if source_hash_at(c, repo) == source), None)


@dataclass(frozen=True)
class RunState:
    """Where a run stands: ``complete`` (finished under the study's current fingerprint), ``stale`` (finished
    under another: to run again), ``resume`` (a checkpoint made under the current fingerprint) or ``start``."""

    status: str
    record: dict | None = None


def run_dir(root: Path, run: RunSpec) -> Path:
    return root / run.study / run.name


def done_file(root: Path, run: RunSpec) -> Path:
    return root / ".done" / f"{run.key}.json"


def started_file(root: Path, run: RunSpec) -> Path:
    return root / ".started" / f"{run.key}.json"


def _read_json(path: Path) -> dict | None:
    try:
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
    except (OSError, ValueError):
        return None  # absent or torn
    return record if isinstance(record, dict) else None


def state(root: Path, run: RunSpec, fingerprint: str | None = None) -> RunState:
    """The run's status from its files (reads only). ``fingerprint``: the behaviour fingerprint of the run's study
    now (:mod:`safe_marl.fingerprint`); a run finished or started under another is stale; ``None`` takes any."""
    done = _read_json(done_file(root, run))
    if done is not None:  # a torn record: the run is resumed below, which ends at once if it had finished
        valid = fingerprint is None or done.get("fingerprint") == fingerprint
        return RunState("complete" if valid else "stale", done)
    if any((run_dir(root, run) / "checkpoints").glob("epoch_*")):
        started = _read_json(started_file(root, run)) or {}
        if fingerprint is None or started.get("fingerprint") == fingerprint:
            return RunState("resume")
    return RunState("start")


def write_done(root: Path, run: RunSpec, record: dict) -> None:
    """Mark ``run`` complete, atomically (a kill leaves either no record or the whole one)."""
    path = done_file(root, run)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, record, f"the record of run {run.key}", unique=True)


def write_started(root: Path, run: RunSpec, fingerprint: str) -> None:
    """Note the behaviour a run is started under, so that a later resume continues only the same behaviour."""
    path = started_file(root, run)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, {"fingerprint": fingerprint}, f"the start record of run {run.key}", unique=True)


def protocol_root(base: Path, extra: tuple[str, ...] = ()) -> Path:
    """Where a reproduction's runs live: ``<base>/full`` for the committed protocol, ``<base>/set-<hash>`` for one
    shortened by ``--set`` overrides (so its runs never mix with the full protocol's)."""
    if not extra:
        return base / "full"
    return base / f"set-{hashlib.sha256(json.dumps(list(extra)).encode()).hexdigest()[:12]}"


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

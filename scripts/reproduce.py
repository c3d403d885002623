"""Regenerate every committed result from one command: run each sweep behind docs/results, then its report.

    python scripts/reproduce.py                       # everything: ~600 full-protocol runs, then the eight reports
    python scripts/reproduce.py --only thesis_two     # one study (and the reports it completes)
    python scripts/reproduce.py --only baselines_two baselines   # the Lagrangian baselines (80 runs)
    python scripts/reproduce.py --only baselines_probe baselines_grid   # the fair baseline's tuning (28 runs)
    python scripts/reproduce.py --only baselines_v2   # its study (80 runs, about 7 h on 2 cores)
    python scripts/reproduce.py --only baselines_v2_absorbing   # its post-hoc arm (20 runs, about 2 h)
    python scripts/reproduce.py --plan                # what would run, what is done, the CPU floor; runs nothing
    python scripts/reproduce.py --set train.epochs=1 --set train.steps_per_epoch=300   # a shortened protocol

    python scripts/reproduce.py --migrate multirun/reproduce/66f9b4961bb9   # adopt an older source-keyed root

Runs are keyed by what the code *does*: every study has a behaviour fingerprint (``safe_marl/fingerprint.py``:
short golden runs of its settings, its composed settings, the versions of torch, torchrl and tensordict), and a
finished run stays valid while its study's fingerprint is the one its record names, whatever the source text
says. So a refactor keeps every run, and a change of behaviour makes exactly the studies it reaches stale; the
same command reruns those (and only those). The golden runs take a few minutes, once per source: their
fingerprints are cached under ``<root>/.fingerprints``. The command picks up where it stopped: a valid finished run
is skipped, a run with a checkpoint started under today's fingerprint is resumed from it, and any other starts
again. Runs live under ``multirun/reproduce/full/<study>/<run>`` (``set-<hash>`` with ``--set`` overrides, so a
shortened protocol never mixes with the full one); a finished run's folder holds ``fingerprint.json``, which the
pages read to record where they came from (``scripts/results_status.py`` checks them).
``--jobs`` runs (default: one per core) go at once, each with one update thread; one progress bar counts them.
Killing this command kills its runs (they die with it); ``kill -USR1`` stops it cleanly instead (the runs in
flight finish and get their records, no new one starts). A second command on the same root is refused while
one runs. Before it starts, it prints per study the fingerprint, the runs finished, valid and stale, and the cost of
bringing it current; then the CPU floor of the job: the fewest and most updates the runs can make (the thesis
schedule's bounds), times each update's matmul FLOPs, over this machine's measured matmul rate times its cores,
and beside it a measured floor that adds collection, evaluation and pre-training (the golden runs' timing scaled
by steps); at the end the wall time beside both floors for the runs made. Reports go to ``docs/results``
(the committed pages), or to ``<root>/reports`` with ``--set`` or ``--where``, or to ``--reports-out``.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import io
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from tqdm.auto import tqdm

from safe_marl.cli import user_errors_exit
from safe_marl import run_records
from safe_marl.diskio import write_json_atomic, write_text_atomic
from safe_marl.fingerprint import fingerprints
from safe_marl.report.provenance import FINGERPRINT_FILE, pages, regenerate_command, stamp, studies_under
from safe_marl.reproduction import (ROOT, RunSpec, RunState, Study, code_fingerprint, commit_of_source, done_file,
                                    expand, protocol_root, reused, run_dir, state, updates_bounds, write_done,
                                    write_started)
from safe_marl.training.threads import usable_cores

FAMILIES = "reward,clipping,geometry,observation,stored_observation,init,safety_model,learner,evaluation"
# Each study as the committed reports used it (docs/results/*: the sweeps their heads list).
STUDIES = (
    Study("thesis_single", "thesis_single"),
    Study("thesis_two", "thesis_two", {"safety": "none,rasm,rsgsm"}),
    Study("thesis_code_single", "thesis_code_single"),
    Study("thesis_code_two", "thesis_code_two"),
    # the ablations' "none" rows are the base protocols' own sweeps (thesis_code_two, thesis_two)
    Study("ablation_two", "ablation_two", {"+ablation/to_text": FAMILIES}),
    Study("ablation_two_reverse", "ablation_two_reverse", {"+ablation/to_code": FAMILIES}),
    Study("converged_two", "converged_two", reuse={"thesis_two": {"safety": "none"}}),
    Study("joint_two", "joint_two", {"safety": "joint,joint_analytic"}, reuse={"thesis_two": {"safety": "none,rsgsm"}}),
    # the golden runs see 2 and 3 agents with every layer, 8 with the cheap ones (the learned joint layer's
    # fallback costs a minute per golden run at 8 agents)
    Study("scaling", "scaling", {"train.epochs": "3"},
          golden=({"agents": "2"}, {"agents": "3"}, {"agents": "8", "safety": "none"}, {"agents": "8", "safety": "rgsm"},
                  {"agents": "8", "safety": "joint_analytic"})),
    # the Lagrangian baselines beside the safety layers; two agents' Unsafe runs are thesis_two's
    Study("baselines_two", "baselines", {"+baseline": "iddpg_lag,iddpg_lag_tight,maddpg_lag,maddpg_lag_tight,"
                                         "rsgsm_converged,joint_converged,joint_analytic", "agents": "2"},
          reuse={"thesis_two": {"safety": "none"}}),
    Study("baselines", "baselines", {"agents": "4"}),
    Study("vmas_navigation", "vmas_navigation", env_family="vmas"),
    # the fair Lagrangian baseline (issue 32): the horizon probe and the tuning grid, on tuning seeds
    Study("baselines_probe", "baselines_probe"),
    Study("baselines_grid", "baselines_grid"),
    # its study on fresh seeds, with the grid's frozen winner
    Study("baselines_v2", "baselines_v2"),
    # its post-hoc arm: the Lagrangian learners with an absorbing failure (added after the study's first seed)
    Study("baselines_v2_absorbing", "baselines_v2_absorbing"),
)


@dataclass(frozen=True)
class Report:
    """A committed page: the script that writes it, the studies it reads, where it goes, its notes file."""

    script: str
    studies: tuple[str, ...]
    out: str
    notes: str | None


REPORTS = (
    Report("report.py", ("thesis_single", "thesis_two", "thesis_code_single", "thesis_code_two", "ablation_two",
                         "ablation_two_reverse"), ".", "docs/results/report_notes.md"),
    Report("report.py", ("converged_two",), "converged", "docs/results/converged/notes.md"),
    Report("report.py", ("joint_two",), "joint_two", None),
    Report("scaling_report.py", ("scaling",), ".", "docs/results/scaling_notes.md"),
    Report("baselines_report.py", ("baselines_two", "baselines"), "baselines_v1",
           "docs/results/baselines_v1/notes.md"),
    Report("vmas_report.py", ("vmas_navigation",), ".", "docs/results/vmas_notes.md"),
    Report("baselines_tuning_report.py", ("baselines_probe", "baselines_grid"), ".",
           "docs/results/baselines_tuning_notes.md"),
    Report("fair_baselines_report.py", ("baselines_v2", "baselines_v2_absorbing"), ".",
           "docs/results/baselines_notes.md"),
)


def plan(only: list[str] | None, extra: tuple[str, ...], where: dict[str, set[str]] | None = None,
         ) -> tuple[list[RunSpec], dict[str, list[RunSpec]]]:
    """The runs to make (each once) and, per study, every run it reads (its own and the ones it reuses);
    ``where`` keeps only the runs whose sweep values are among those given (``{"seed": {"0", "1"}}``)."""
    names = [s.name for s in STUDIES]
    for name in only or []:
        if name not in names:
            raise ValueError(f"unknown study {name!r}; allowed: {', '.join(names)}")
    own = {s.name: expand(s, extra) for s in STUDIES}
    members = {s.name: own[s.name] + reused(s, own) for s in STUDIES}
    swept = {k for n in (only or names) for r in members[n] for k, _ in r.params}
    for key, values in (where or {}).items():
        if key not in swept:
            raise ValueError(f"--where {key}=...: {key!r} is not swept by these studies; allowed: "
                             f"{', '.join(sorted(swept))}")
        members = {n: [r for r in m if r.value(key) is None or r.value(key) in values] for n, m in members.items()}
    chosen = only or names
    runs, seen = [], set()
    for name in chosen:
        for run in members[name]:
            if run.key not in seen:
                seen.add(run.key)
                runs.append(run)
    return runs, {n: members[n] for n in chosen}


# ------------------------------------------------------------------------------------------------ the floor
def floor_model(runs: list[RunSpec]) -> dict[str, tuple[int, int, float]]:
    """Per run: the fewest and most updates it can make and one update's matmul FLOPs, from its composed config
    (one composition per distinct learner shape: the values other than seed and safety)."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from safe_marl.algorithms import DDPGAgents
    from safe_marl.algorithms.flops import update_flops
    from safe_marl.structured_configs import register_configs

    register_configs()

    shapes: dict[tuple, tuple] = {}
    out = {}
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for run in runs:
            shape = tuple(o for o in run.overrides if not o.startswith(("seed=", "safety=")))
            if shape not in shapes:
                cfg = compose("config", overrides=[*shape, "hydra.mode=RUN"])
                algo, env = instantiate(cfg.algo), instantiate(cfg.env, num_envs=1)
                flops = update_flops(DDPGAgents(env, algo), algo.batch_size)
                bounds = updates_bounds(cfg.train.epochs * cfg.train.steps_per_epoch, algo.update_after,
                                        env.max_steps, algo.updates_per_episode, algo.utd_ratio)
                pre = cfg.safety.pretrain
                steps = (cfg.train.epochs * cfg.train.steps_per_epoch, cfg.train.epochs * cfg.train.eval_steps,
                         pre.epochs * (pre.steps_per_epoch + pre.eval_steps) + pre.quality_steps)
                shapes[shape] = (*bounds, flops, *steps)
            out[run.key] = shapes[shape]
    return out


# the golden protocol's steps of each phase (safe_marl.fingerprint.SHORT): what a measured phase is scaled from
GOLDEN_STEPS = {"collection": 2 * 600, "evaluation": 2 * 150, "before_loop": 300 + 100 + 200}


def measured_seconds(run: RunSpec, model: dict, records: dict[str, dict]) -> float:
    """One run's collection, evaluation and pre-training seconds at the full protocol, scaled by steps from the
    golden run of its variant (the mean of its study's golden runs where the variant has none); its updates are
    left to the matmul floor. The env counts are the study's own in both, so a step ratio is an iteration ratio."""
    phases = records[run.study]["phases"]
    variant = RunSpec(run.study, tuple((k, v) for k, v in run.params if k != "seed"), ()).key
    own = [p for name, p in phases.items() if name.rsplit("__", 1)[0] == variant]
    chosen = own or list(phases.values())
    train_steps, eval_steps, pretrain_steps = model[run.key][3:6]
    total = 0.0
    for p in chosen:
        pretrain = p["before_loop"] * (pretrain_steps / GOLDEN_STEPS["before_loop"] if p.get("pretrained") else 1.0)
        total += (p["collection"] * train_steps / GOLDEN_STEPS["collection"]
                  + p["evaluation"] * eval_steps / GOLDEN_STEPS["evaluation"] + pretrain)
    return total / len(chosen)


COUNTS = ROOT / "docs" / "results" / "update_counts.json"
RECORDS = ROOT / "records"  # committed records of finished runs (safe_marl.run_records)


def read_counts(path: Path) -> dict[str, int]:
    """Updates per run key made by an earlier full-protocol reproduction (``{}`` without one)."""
    try:
        with open(path, encoding="utf-8") as f:
            counts = json.load(f)
    except (OSError, ValueError):
        return {}
    return {k: int(v) for k, v in counts.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 and v == int(v)}


def write_counts(path: Path, counts: dict[str, int]) -> None:
    write_text_atomic(path, json.dumps(dict(sorted(counts.items())), indent=1) + "\n", "the runs' update counts")


def floor_line(todo: list[tuple[RunSpec, str]], model: dict, counts: dict[str, int], rate: float, n_cores: int) -> str:
    """The job's CPU floor: its updates' matmul FLOPs over the matmul rate of every core, estimated from the
    updates the same runs made before where known (``counts``) and the schedule's fewest elsewhere, with the
    schedule's bounds beside it."""
    over = rate * n_cores
    estimate = sum(counts.get(r.key, model[r.key][0]) * model[r.key][2] for r, _ in todo) / over
    low = sum(model[r.key][0] * model[r.key][2] for r, _ in todo) / over
    high = sum(model[r.key][1] * model[r.key][2] for r, _ in todo) / over
    known = sum(r.key in counts for r, _ in todo)
    return (f"CPU floor of the {len(todo)} runs to make: {estimate:.0f} s ({estimate / 3600:.2f} h) of update matmuls "
            f"at {rate / 1e9:.1f} GFLOP/s per core x {n_cores} cores ({known} runs' update counts from "
            f"{COUNTS.relative_to(ROOT)}, the rest at the schedule's fewest); the schedule allows "
            f"{low:.0f}-{high:.0f} s; load average {os.getloadavg()[0]:.1f}")


# ------------------------------------------------------------------------------------------------- running
def _die_with_parent(parent: int) -> None:
    """In the child: get SIGKILL when this command (pid ``parent``) dies, however it dies (Linux), so no run
    outlives it."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if os.getppid() != parent:  # the command died between the fork and the prctl: no signal will come
        os._exit(1)




def launch(run: RunSpec, root: Path, status: str, fingerprint: str) -> tuple[int, float]:
    """Run (or resume) one run to its end in a subprocess under its study's behaviour ``fingerprint``; on success
    write its record. Returns (rc, seconds)."""
    folder = run_dir(root, run)
    if status in ("start", "stale") and folder.exists():
        shutil.rmtree(folder)  # killed before its first checkpoint, or made by other behaviour: nothing to continue
    write_started(root, run, fingerprint)
    args = [sys.executable, str(ROOT / "scripts" / "train.py"), *run.overrides, "hydra.mode=RUN",
            f"hydra.run.dir={folder}", "update_threads=1", "progress=false"]
    if status == "resume":
        args.append(f"resume={folder}")
    log = root / "logs" / f"{run.key}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a", encoding="utf-8") as f:
        f.write(f"$ {shlex.join(args)}\n")
        f.flush()
        rc = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, check=False,
                            preexec_fn=partial(_die_with_parent, os.getpid())).returncode
    wall = time.perf_counter() - t0
    if rc == 0:
        write_json_atomic(folder / FINGERPRINT_FILE, {"study": run.study, "fingerprint": fingerprint},
                          f"the fingerprint of run {run.key}")
        write_done(root, run, {"wall_s": wall, "fingerprint": fingerprint, **_made(folder)})
    return rc, wall


def _made(folder: Path) -> dict:
    """What a finished run made: its updates (the last record's counter) and the commit it ran."""
    updates, code = None, None
    try:
        with open(folder / "metrics.jsonl", encoding="utf-8") as f:
            for line in f:
                updates = json.loads(line).get("train/updates", updates)
        with open(folder / "run.json", encoding="utf-8") as f:
            code = json.load(f).get("code")
    except (OSError, ValueError):
        pass
    return {"updates": None if updates is None else int(updates), "code": code}


def lock(root: Path):
    """Hold ``<root>/.lock`` for this process (released when it exits, however it exits)."""
    root.mkdir(parents=True, exist_ok=True)
    handle = open(root / ".lock", "a")  # noqa: SIM115 - held open for the process's life
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise ValueError(f"another scripts/reproduce.py is running on {str(root)!r}; wait for it or stop it") from None
    return handle


class Drain:
    """SIGUSR1 asks for a clean stop: the runs in flight finish (and get their records), no new one starts."""

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame) -> None:
        self.requested = True
        tqdm.write("draining (SIGUSR1): the runs in flight finish, no new run starts; run the same command again "
                   "to go on")


def run_all(todo: list[tuple[RunSpec, str]], root: Path, jobs: int, done: int, total: int,
            prints: dict[str, str], drain: Drain | None = None) -> tuple[list[RunSpec], list[RunSpec]]:
    """Run ``todo`` ``jobs`` at a time under one progress bar; return the runs that failed and those not started
    (after a :class:`Drain` request)."""
    failed = []
    drain = drain or Drain()
    bar = tqdm(total=total, initial=done, unit="run", desc="reproduce", dynamic_ncols=True,
               mininterval=1.0 if sys.stderr.isatty() else 60.0)
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        pending = list(todo)
        running: dict[Future, RunSpec] = {}
        while (pending and not drain.requested) or running:
            while pending and len(running) < jobs and not drain.requested:
                run, status = pending.pop(0)
                running[pool.submit(launch, run, root, status, prints[run.study])] = run
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                run = running.pop(future)
                rc, _ = future.result()
                if rc != 0:
                    failed.append(run)
                    tqdm.write(f"failed (rc {rc}): {run.key}; log: {root / 'logs' / (run.key + '.log')}")
                bar.update(1)
    bar.close()
    return failed, [run for run, _ in pending]


def reports(members: dict[str, list[RunSpec]], root: Path, out: Path, committed: bool, prints: dict[str, str]
            ) -> None:
    """Write every report whose runs here are all complete. Into the committed pages (``committed``) only a report
    whose every study ran; elsewhere also one over the studies of it that ran (``--only``)."""
    for report in REPORTS:
        studies = tuple(s for s in report.studies if s in members)
        missing = [s for s in report.studies if s not in members]
        if not studies or (missing and committed):
            if studies:
                print(f"skipped {report.script} --out {out / report.out}: it also reads {', '.join(missing)}")
            continue
        runs = [r for s in studies for r in members[s]]
        if any(state(root, r, prints[r.study]).status != "complete" for r in runs):
            print(f"skipped {report.script} --out {out / report.out}: not every run of {', '.join(studies)} "
                  "is complete")
            continue
        own = []
        for study in studies:  # a study's folder, unless it also holds runs that are not wanted here (--where)
            wanted = {run_dir(root, r) for r in runs if r.study == study}
            held = {p for p in (root / study).iterdir() if p.is_dir()}
            own += [str(root / study)] if held == wanted else sorted(map(str, wanted))
        borrowed = [str(run_dir(root, r)) for r in runs if r.study not in studies]
        args = [sys.executable, str(ROOT / "scripts" / report.script), *own, *borrowed, "--out", str(out / report.out)]
        if report.notes and (ROOT / report.notes).is_file():
            args += ["--notes-file", report.notes]
        subprocess.run(args, cwd=ROOT, check=True)


def study_lines(members: dict[str, list[RunSpec]], states: dict[str, RunState], records: dict[str, dict],
                costs: dict[str, float]) -> list[str]:
    """Per study: its behaviour fingerprint, its runs finished (valid or stale) and what bringing it current
    costs (core-seconds of the runs still to make, at the measured floor)."""
    lines = []
    for name, runs in members.items():
        st = [states[r.key].status for r in runs]
        todo = [r for r in runs if states[r.key].status != "complete"]
        cost = sum(costs[r.key] for r in todo)
        lines.append(f"  {name:<22} {records[name]['fingerprint']}  {len(runs):>3} runs: "
                     f"{st.count('complete') + st.count('stale'):>3} finished, {st.count('complete'):>3} valid, "
                     f"{st.count('stale'):>3} stale, {len(todo):>3} to make ({cost / 3600:.2f} core-h)")
    return lines


LEGACY_NAME = re.compile(r"[0-9a-f]{12}")  # a root named by the source hash of the code that made its runs
RESULTS = ROOT / "docs" / "results"


def _legacy_fingerprints(legacy: Path, studies: list[Study], records: dict[str, dict], cache: Path, jobs: int
                         ) -> tuple[dict[str, dict], str]:
    """The fingerprints the code that made ``legacy``'s runs gives ``studies``, and that code in words: the
    commit whose result code hashes to the root's name, checked out from git into a temporary folder."""
    if legacy.name == code_fingerprint(ROOT):
        return {s.name: records[s.name] for s in studies}, "this tree's very source"
    commit = commit_of_source(legacy.name)
    if commit is None:
        raise ValueError(f"--migrate {legacy}: no commit of this repository's history has result code hashing to "
                         f"{legacy.name!r}; its runs cannot be checked, so they stay where they are")
    print(f"{legacy}: made by the result code of commit {commit[:10]}; running its golden runs there")
    with tempfile.TemporaryDirectory(prefix="migrate-") as tmp:
        archive = subprocess.run(["git", "archive", commit], cwd=ROOT, check=True, capture_output=True).stdout
        with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
            tar.extractall(tmp, filter="data")
        return fingerprints(studies, cache, code_root=Path(tmp), jobs=jobs, log=print), f"commit {commit[:10]}"


def pages_made_from(legacy: Path, results: Path = RESULTS) -> dict[Path, list[str]]:
    """The pages under ``results`` whose regenerate command reads runs of ``legacy``, with the studies it reads."""
    made_from = {page: studies_under(command, legacy.name) for page in pages(results)
                 if (command := regenerate_command(page)) is not None}
    return {page: named for page, named in made_from.items() if named}


def migrated_studies(legacy: Path, studies: list[Study], results: Path = RESULTS) -> set[str]:
    """The studies a migration of ``legacy`` concerns: those with a folder there, and those its pages read."""
    return ({s.name for s in studies if (legacy / s.name).is_dir()}
            | {n for named in pages_made_from(legacy, results).values() for n in named})


def migrate(legacy: Path, root: Path, studies: list[Study], records: dict[str, dict], cache: Path, jobs: int,
            results: Path = RESULTS) -> int:
    """Adopt a source-hash root (``multirun/reproduce/<12 hex>``, from before runs were keyed by behaviour): where
    the code that made its runs gives their study's golden runs today's bytes, move its finished runs into
    ``root`` as valid; and give every page under ``results`` whose regenerate command reads that root the
    fingerprints of the code that made it (:func:`~safe_marl.report.provenance.stamp`), current or not. A root
    not on this machine (its name alone) still dates its pages. Returns the runs moved; the runs of a study that
    behaves differently now stay where they are, said in a line."""
    made_from = pages_made_from(legacy, results)
    wanted = migrated_studies(legacy, studies, results)
    chosen = [s for s in studies if s.name in wanted]
    if not chosen:
        raise ValueError(f"--migrate {legacy}: no study folder there and no page under {results} made from it; "
                         f"allowed: a multirun/reproduce/<code> folder holding some of "
                         f"{', '.join(s.name for s in studies)}")
    old, code = _legacy_fingerprints(legacy, chosen, records, cache, jobs)
    moved = 0
    for study in chosen:
        then, now = old[study.name]["fingerprint"], records[study.name]["fingerprint"]
        if then != now:
            differ = sorted(k for k, v in records[study.name]["golden"].items()
                            if old[study.name]["golden"].get(k) != v)
            print(f"  {study.name}: behaves differently now ({then} then, {now} now; golden runs that differ: "
                  f"{', '.join(differ) or 'none: its settings or the versions differ'}): its runs stay stale")
            continue
        count = 0
        for run in expand(study):
            record = state(legacy, run).record
            src, dst = run_dir(legacy, run), run_dir(root, run)
            if record is None or not src.is_dir() or dst.exists():
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
            write_json_atomic(dst / FINGERPRINT_FILE, {"study": run.study, "fingerprint": now},
                              f"the fingerprint of run {run.key}")
            write_done(root, run, {**record, "fingerprint": now, "migrated_from": str(legacy)})
            done_file(legacy, run).unlink()
            count += 1
        here = "" if legacy.is_dir() else " (its runs are not on this machine)"
        print(f"  {study.name}: behaves as today ({now}); {count} finished runs migrated{here}")
        moved += count
    for page, named in made_from.items():
        stamp(page, {n: old[n]["fingerprint"] for n in named}, regenerate_command(page),
              note=f"made from the runs under {legacy.name}/, by the result code of {code}; dated by "
                   f"`python scripts/reproduce.py --migrate multirun/reproduce/{legacy.name}`")
        print(f"  {page}: provenance recorded ({', '.join(named)})")
    return moved


@user_errors_exit
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", metavar="STUDY", help="these studies only: "
                        + ", ".join(s.name for s in STUDIES))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a Hydra override for every run (repeatable), e.g. train.epochs=1")
    parser.add_argument("--where", action="append", default=[], metavar="KEY=V1,V2",
                        help="only the runs whose sweep value of KEY is one of these (repeatable), e.g. seed=0,1")
    parser.add_argument("--jobs", type=int, default=usable_cores(), help="runs at once (default: the CPU cores)")
    parser.add_argument("--root", type=Path, default=ROOT / "multirun" / "reproduce",
                        help="where the runs go: <root>/full, or <root>/set-<hash> with --set (default: "
                        "multirun/reproduce)")
    parser.add_argument("--reports-out", type=Path, help="where the reports go (default: docs/results; "
                        "<root>/<protocol>/reports with --set or --where)")
    parser.add_argument("--no-reports", action="store_true", help="run, but write no report")
    parser.add_argument("--plan", action="store_true", help="print what would run and the floor; run nothing")
    parser.add_argument("--save-records", nargs="?", type=Path, const=RECORDS, metavar="DIR",
                        help="write a small record of every complete run (its files but its checkpoints) to "
                        "DIR/<study>/<run>.json.xz (default: records/), for committing; then stop")
    parser.add_argument("--restore-records", nargs="?", type=Path, const=RECORDS, metavar="DIR",
                        help="first put back, from DIR (default: records/), every run that is not complete here "
                        "and whose record has the study's fingerprint of today; then plan as usual")
    parser.add_argument("--migrate", nargs="+", type=Path, metavar="DIR", default=[],
                        help="move the finished runs of earlier source-keyed roots (multirun/reproduce/<code>) "
                        "whose behaviour is today's, then plan as usual")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    for override in args.set:
        if "=" not in override or override.startswith(("hydra", "-")):
            raise ValueError(f"--set takes KEY=VALUE for a run setting, got {override!r}")
    extra = tuple(args.set)
    where = {}
    for item in args.where:
        key, _, values = item.partition("=")
        if not key or not values:
            raise ValueError(f"--where takes KEY=V1,V2 (a sweep key and its values), got {item!r}")
        where[key] = {v.strip() for v in values.split(",")}
    for legacy in args.migrate:
        if not LEGACY_NAME.fullmatch(legacy.name):
            raise ValueError(f"--migrate {legacy}: not a source-hash root; allowed: multirun/reproduce/<12 hex "
                             "digits> (a folder, or the name of one not on this machine)")
    runs, members = plan(args.only, extra, where)
    root = protocol_root(args.root, extra)
    # every study whose runs are read, including the owners of reused runs: a run is valid under its own study's
    # (with --migrate, also every study of the old roots' folders and of the pages made from them)
    needed = {r.study for r in runs} | set(members)
    needed |= {n for legacy in args.migrate for n in migrated_studies(legacy, list(STUDIES))}
    records = fingerprints([s for s in STUDIES if s.name in needed],
                           args.root / ".fingerprints", jobs=args.jobs, log=print)
    prints = {name: rec["fingerprint"] for name, rec in records.items()}
    if args.migrate:
        handle = lock(root)
        for legacy in args.migrate:
            migrate(legacy, root, [s for s in STUDIES if s.name in records], records, args.root / ".fingerprints",
                    args.jobs)
        handle.close()
    if args.restore_records:
        handle = lock(root)
        restored, notes = run_records.restore(args.restore_records, root, runs, prints,
                                              {name: rec["versions"] for name, rec in records.items()})
        handle.close()
        print("\n".join([*notes, f"restored {restored} complete run(s) from {args.restore_records}"]))
    states = {r.key: state(root, r, prints[r.study]) for r in runs}
    if args.save_records:
        complete = [r for r in runs if states[r.key].status == "complete"]
        written, unchanged = run_records.save(root, complete, args.save_records,
                                              {name: rec["versions"] for name, rec in records.items()})
        print(f"records of the complete runs under {args.save_records}: {written} written, {unchanged} unchanged; "
              f"{len(runs) - written - unchanged} run(s) not complete, no record")
        return 0
    todo = [(r, states[r.key].status) for r in runs if states[r.key].status != "complete"]
    done = len(runs) - len(todo)
    count = {k: sum(s == k for _, s in todo) for k in ("stale", "resume", "start")}
    print(f"{len(runs)} runs in {len(members)} studies under {root}: {done} complete and valid, {count['stale']} "
          f"stale (finished under other behaviour: to run again), {count['resume']} to resume, {count['start']} "
          "to start")

    from safe_marl.algorithms.flops import matmul_rate

    model = floor_model(runs)
    rate, n_cores = matmul_rate(1), usable_cores()
    counts = read_counts(COUNTS)
    costs = {r.key: measured_seconds(r, model, records)
             + counts.get(r.key, model[r.key][0]) * model[r.key][2] / rate for r in runs}
    print("per study: behaviour fingerprint, runs, and the cost of bringing it current at the measured floor:")
    print("\n".join(study_lines(members, states, records, costs)))
    print(floor_line(todo, model, counts, rate, n_cores))
    measured = sum(costs[r.key] for r, _ in todo) / n_cores
    print(f"measured floor of the {len(todo)} runs to make: {measured:.0f} s ({measured / 3600:.2f} h) over "
          f"{n_cores} cores: collection, evaluation and pre-training scaled by steps from the golden runs' timing, "
          "updates at the matmul floor")
    if args.plan:
        for r in runs:
            print(f"  {states[r.key].status:>8}  {r.key}")
        return 0
    handle = lock(root)
    drain = Drain()
    signal.signal(signal.SIGUSR1, drain)
    t0 = time.perf_counter()
    failed, left = run_all(todo, root, args.jobs, done, len(runs), prints, drain)
    wall = time.perf_counter() - t0
    made = {r.key: state(root, r).record or {} for r, _ in todo if r not in failed and r not in left}
    floor = sum((m.get("updates") or 0) * model[k][2] for k, m in made.items()) / (rate * n_cores)
    if todo:
        made_measured = sum(costs[k] - counts.get(k, model[k][0]) * model[k][2] / rate for k in made) / n_cores
        print(f"wall time {wall:.0f} s for {len(made)} runs; the floor of the updates they made (resumed runs: all "
              f"their updates) is {floor:.3g} s: {wall / max(floor, 1e-9):.3g}x the floor; with their collection, "
              f"evaluation and pre-training at the measured floor, {floor + made_measured:.3g} s: "
              f"{wall / max(floor + made_measured, 1e-9):.3g}x")
    handle.close()
    if not extra:  # full-protocol counts: the next reproduction's floor estimate
        write_counts(COUNTS, {**counts, **{k: m["updates"] for k, m in made.items() if m.get("updates")}})
    if failed:
        print(f"error: {len(failed)} run(s) failed; run the same command again to retry them", file=sys.stderr)
        return 1
    if left:
        print(f"stopped on request: {len(left)} run(s) not started; run the same command again to go on "
              "(no report written)")
        return 0
    if not args.no_reports:
        # a shortened protocol or a subset of the seeds is not what the committed pages report
        out = args.reports_out or (root / "reports" if extra or where else ROOT / "docs" / "results")
        reports(members, root, out, committed=out.resolve() == (ROOT / "docs" / "results").resolve(), prints=prints)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

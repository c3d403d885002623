"""Wall time of the full thesis protocol and where it goes, against the thesis code's 240 s.

    python scripts/bench_train.py                         # safety=rsgsm agents=2, env.num_envs=20 and 1
    python scripts/bench_train.py --envs 20 -- train.epochs=2   # extra Hydra overrides after --

Each run is the real CLI (``python scripts/train.py safety=rsgsm agents=2 logger=csv progress=false
env.num_envs=E``) in a subprocess, timed from launch to exit. The breakdown comes from the run's files: its
``run.json``, written once every setting is validated, and its ``timing.json`` (the trainer's perf_counter
accumulators, and the loop's start ``run_started_at``):

- startup: launch to ``run.json`` (interpreter, imports, Hydra's composition, the settings' validation);
- pre-training: ``run.json`` to the loop's start (safety pre-training, the learner, the first reset);
- collection, updates, evaluation, checkpoints, logging: inside the loop;
- the rest: exit and what the timers do not cover.

The thesis's original code takes 240 s for the same protocol on this 2-core machine at its best (one torch
thread); the goal is 10x (<= 24 s) with 20 envs and <= 60 s with one. Writes bench_results/bench_train.json.

    python scripts/bench_train.py --envs 20 --threads auto 1 2        # update_threads values side by side
    python scripts/bench_train.py --envs 20 --under-load              # the same under a busy machine

``--under-load`` starts two other torch jobs per core (each a loop of 256x256 matmuls on two threads, the load of
a shared machine where the scheduler takes cores away from a multi-threaded update) and times the default
(``update_threads=auto``) and ``update_threads=1`` under that same load, in alternating order; the goal is the
default within 1.2x of the one-thread run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
THESIS_CODE_S = 240.0
GOALS = {20: 24.0, 1: 60.0}
PHASES = ("collection", "updates", "evaluation", "checkpoints", "logging")


def _launch(args: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *args], capture_output=True, text=True,
                         env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"error: train.py {' '.join(args)} failed:\n{out.stderr[-2000:]}")
    return wall


LOAD_JOB = """
import torch
torch.set_num_threads(2)
a, b = torch.randn(256, 256), torch.randn(256, 256)
while True:
    a = torch.mm(a, b).tanh_()
"""


def start_load(per_core: int = 2) -> list[subprocess.Popen]:
    """``per_core`` torch matmul loops (two threads each) per CPU core, until :func:`stop_load`."""
    from safe_marl.training.threads import usable_cores

    cores = usable_cores()
    jobs = [subprocess.Popen([sys.executable, "-c", LOAD_JOB], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(per_core * cores)]
    time.sleep(2.0)  # imports done, every job in its loop
    return jobs


def stop_load(jobs: list[subprocess.Popen]) -> None:
    for job in jobs:
        job.kill()
    for job in jobs:
        job.wait()


def bench(num_envs: int, safety: str, agents: int, overrides: list[str], env: dict) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        args = [f"safety={safety}", f"agents={agents}", "logger=csv", "progress=false", f"env.num_envs={num_envs}",
                f"hydra.run.dir={tmp}/run", *overrides]
        launched = time.time()
        wall = _launch(args, env)
        timing = json.loads((Path(tmp) / "run" / "timing.json").read_text())
        validated = (Path(tmp) / "run" / "run.json").stat().st_mtime
    before_loop = timing["run_started_at"] - launched
    row = {"num_envs": num_envs, "safety": safety, "agents": agents, "overrides": overrides, "wall_s": wall,
           "startup_s": validated - launched, "pretraining_s": timing["run_started_at"] - validated}
    row.update({f"{k}_s": timing[k] for k in PHASES})
    row["other_s"] = wall - before_loop - sum(timing[k] for k in PHASES)
    row["thesis_code_s"] = THESIS_CODE_S
    row["speedup_vs_thesis_code"] = THESIS_CODE_S / wall
    row["iterations"] = timing.get("iterations")
    row["ms_per_iteration_collection"] = 1e3 * timing["collection"] / max(timing.get("iterations") or 1, 1)
    row["updates"] = timing.get("updates_run")
    row["ms_per_update"] = 1e3 * timing["updates"] / max(timing.get("updates_run") or 1, 1)
    row["update_threads"] = timing.get("update_threads")
    row["updates_per_iteration"] = timing.get("updates_per_iteration", {})
    return row


def histogram(row: dict) -> str:
    """``updates in one iteration: iterations`` of a run, e.g. ``0: 5640, 10: 360``."""
    counts = row["updates_per_iteration"]
    busy = sum(v for k, v in counts.items() if k != "0")
    return (f"updates per iteration (updates: iterations): {', '.join(f'{k}: {v}' for k, v in counts.items())}; "
            f"{busy} of {sum(counts.values())} iterations update, at most {max(map(int, counts), default=0)} at once")


def step_path(num_envs: int, safety: str, agents: int, blocks: int = 7, iterations: int = 300) -> dict:
    """ms per iteration of the lean step path against TorchRL's collector path (as the trainer ran it before),
    in alternating blocks so that a busy machine slows both alike; plus the lean path's parts."""
    import statistics

    import torch
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

    from safe_marl.algorithms import DDPGAgents, DDPGSettings
    from safe_marl.envs import ReachEnv
    from safe_marl.safety.build import build_safety_layer
    from safe_marl.safety.pretrain import PretrainSettings, collect_transitions, collector_transitions
    from safe_marl.training.episodes import EpisodeTracker
    from safe_marl.training.loop import StepPath, actor_of
    from safe_marl.training.replay import ReplayBuffer

    torch.set_num_threads(1)
    torch.manual_seed(0)
    env = ReachEnv(agents, num_envs, seed=0)
    learner = DDPGAgents(env, DDPGSettings())
    learner.start.random.fill_(False)
    layer = None
    if safety != "none":
        layer, _ = build_safety_layer(env, safety, pretrain=PretrainSettings(epochs=0), progress=False)
    keys = [("agents", "observation"), ("agents", "action"), ("next", "agents", "observation"),
            ("next", "agents", "reward"), ("next", "agents", "done"), ("next", "agents", "terminated")]
    collector = Collector(env, learner.policy(layer), frames_per_batch=num_envs, total_frames=-1,
                          track_traj_ids=False, auto_register_policy_transforms=False)
    old_buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(10**6), sampler=RandomSampler(), batch_size=256)
    iterator = iter(collector)
    env2 = ReachEnv(agents, num_envs, seed=0)
    path = StepPath(env2, actor_of(learner), layer, 0.01, stagger=True)
    path.reset()
    buffer, tracker = ReplayBuffer(10**6, agents, env2.params.obs_dim), EpisodeTracker(num_envs, agents)

    def old(n):
        for _ in range(n):
            batch = next(iterator)
            old_buffer.extend(batch.reshape(-1).select(*keys))

    def new(n):
        for _ in range(n):
            st = path.step(random=False, explore=True)
            buffer.extend(st.observation, st.action, st.reward, st.next_observation, st.agent_terminated,
                          st.agent_done, defer=True)  # as the trainer's lean path stores
            tracker.step(st.reward.squeeze(-1), st.done.squeeze(-1), any_done=st.ended)

    def timed(fn, n):
        t0 = time.perf_counter()
        fn(n)
        return 1e3 * (time.perf_counter() - t0) / n

    old(20), new(20)
    pairs = [(timed(old, iterations), timed(new, iterations)) for _ in range(blocks)]
    with torch.no_grad():
        obs, state, constraint = path.observation, path.state, path.constraint
        mu = path.act(obs)
        path._agents_in.set("action", mu.clamp(-1, 1))  # the lean path steps the env on tensors: give _step an action
        parts = {"actor": lambda: path.act(obs),
                 "noise": lambda: torch.randn(mu.shape).mul_(0.01).add_(mu).clamp_(-1, 1),
                 "env._step": lambda: env2._step(path._step_in)}
        if layer is not None:
            parts["safety layer"] = lambda: layer.correct(mu, state, constraint)
        part_ms = {k: statistics.median(timed(lambda n, f=f: [f() for _ in range(n)], iterations) for _ in range(3))
                   for k, f in parts.items()}
    collector.shutdown()
    # the safety pre-training's random data: the lean collection against TorchRL's collector, per step of the batch
    data_env, data_steps = ReachEnv(agents, num_envs, seed=3), iterations * num_envs
    data = {"lean": [], "torchrl": []}
    for _ in range(3):
        for name, collect in (("lean", collect_transitions), ("torchrl", collector_transitions)):
            t0 = time.perf_counter()
            collect(data_env, data_steps)
            data[name].append(1e3 * (time.perf_counter() - t0) / iterations)
    return {"num_envs": num_envs, "torchrl_ms": statistics.median(p[0] for p in pairs),
            "lean_ms": statistics.median(p[1] for p in pairs),
            "ratio": statistics.median(p[0] / p[1] for p in pairs), "parts_ms": part_ms,
            "pretrain_data_ms": {k: statistics.median(v) for k, v in data.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[20, 1])
    parser.add_argument("--safety", default="rsgsm")
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "bench_results" / "bench_train.json")
    parser.add_argument("--schedule", action="store_true",
                        help="only the update schedule: 2 epochs with and without train.stagger, histograms")
    parser.add_argument("--step-path", action="store_true",
                        help="only the per-iteration cost: lean path vs TorchRL's collector path, the parts, and "
                             "the pre-training data (collect_transitions vs TorchRL's Collector)")
    parser.add_argument("--threads", nargs="+", default=None,
                        help="update_threads values to time side by side (default: the config's; with "
                             "--under-load: auto and 1)")
    parser.add_argument("--under-load", action="store_true",
                        help="time the runs while two other torch jobs per core run matmul loops")
    parser.add_argument("--repeats", type=int, default=1, help="runs per (envs, threads) cell, alternating")
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides (after --)")
    args = parser.parse_args()
    if args.step_path:
        rows = [step_path(n, args.safety, args.agents) for n in args.envs]
        for r in rows:
            parts = ", ".join(f"{k} {v:.3f}" for k, v in r["parts_ms"].items())
            print(f"num_envs={r['num_envs']}: lean {r['lean_ms']:.3f} ms per iteration, TorchRL collector path "
                  f"{r['torchrl_ms']:.3f} ms ({r['ratio']:.2f}x); parts (ms): {parts}")
            data = r["pretrain_data_ms"]
            print(f"    pre-training data: collect_transitions {data['lean']:.3f} ms per step of the batch, "
                  f"TorchRL's Collector {data['torchrl']:.3f} ms")
        out = args.out.with_name("bench_step_path.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"load_average": os.getloadavg(), "results": rows}, indent=2))
        print(f"written {out}")
        return
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WANDB_MODE": "disabled"}
    if args.schedule:
        for n in args.envs:
            for stagger in ([True, False] if n > 1 else [True]):
                row = bench(n, args.safety, args.agents, ["train.epochs=2", f"train.stagger={str(stagger).lower()}",
                                                         *args.overrides], env)
                print(f"num_envs={n} stagger={stagger}: {histogram(row)}")
        return
    threads = args.threads or (["auto", "1"] if args.under_load else [None])
    load = start_load() if args.under_load else []
    try:
        rows = []
        for n in args.envs:
            for _ in range(args.repeats):  # alternating, so that a change of load slows every value alike
                for t in threads:
                    extra = [f"update_threads={t}"] if t is not None else []
                    row = bench(n, args.safety, args.agents, [*extra, *args.overrides], env)
                    rows.append({**row, "update_threads_setting": t or "config", "under_load": args.under_load})
    finally:
        stop_load(load)
    names = ["startup", "pretraining", *PHASES, "other"]
    print(f"{'envs':>4} | {'threads':>7} | " + " | ".join(f"{n:>11}" for n in names)
          + f" | {'wall':>7} | vs 240 s | goal")
    for r in rows:
        goal = GOALS.get(r["num_envs"]) if not args.under_load else None
        verdict = f"<= {goal:.0f} s: {'met' if r['wall_s'] <= goal else 'MISSED'}" if goal else ""
        print(f"{r['num_envs']:>4} | {r['update_threads_setting']:>7} | "
              + " | ".join(f"{r[n + '_s']:>10.2f}s" for n in names)
              + f" | {r['wall_s']:>6.1f}s | {r['speedup_vs_thesis_code']:>6.1f}x | {verdict}")
        used = r["update_threads"] or {}
        print(f"     collection {r['ms_per_iteration_collection']:.3f} ms per iteration of {r['num_envs']} env(s), "
              f"{r['updates']} updates at {r['ms_per_update']:.2f} ms (update threads: {used.get('mode')}, "
              f"updates by count {used.get('updates_by_threads')}, {used.get('probes')} probes)")
        print(f"     {histogram(r)}")
    if len(threads) > 1:
        for n in args.envs:
            base = [r["wall_s"] for r in rows if r["num_envs"] == n and r["update_threads_setting"] == threads[-1]]
            for t in threads[:-1]:
                walls = [r["wall_s"] for r in rows if r["num_envs"] == n and r["update_threads_setting"] == t]
                ratio = sum(walls) / sum(base)
                graded = args.under_load and t == "auto"
                goal = f" (goal <= 1.2: {'met' if ratio <= 1.2 else 'MISSED'})" if graded else ""
                print(f"num_envs={n}: update_threads={t} takes {ratio:.2f}x the wall time of "
                      f"update_threads={threads[-1]}{' under load' if args.under_load else ''}{goal}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "load_average": os.getloadavg(), "under_load": args.under_load}
    args.out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    print(f"written {args.out} (load average at the end: {meta['load_average'][0]:.1f} on {meta['cpus']} CPUs)")


if __name__ == "__main__":
    main()

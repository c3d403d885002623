"""Throughput of the reach arena: agent-steps/s per backend through env.rollout, step_and_maybe_reset, env.step
and the raw _step, with the FastStepMixin (safe_marl/envs/fast_step.py) on and, for comparison, off.

    python scripts/bench_env.py                      # full grid, writes bench_results/bench_env.json
    python scripts/bench_env.py --quick              # fewer repeats, for a smoke run

Each cell is the median over repeats of agent-steps/s = num_envs * n_agents * steps / seconds, single thread.
Targets on a 2-core CPU: torch >= 10 M agent-steps/s at 4096 envs through env.step, step_and_maybe_reset and
env.rollout (the collector path); pybullet >= 4 k at 1 env. Actions are uniform in [-1, 1], so envs fail and reset
often: the reset path is part of the number. The last lines time the generator calls alone (the step's target
noise, a full reset's draws on the share of steps that reset): an upper bound on step&reset at each batch size.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from safe_marl.envs import ReachEnv
from safe_marl.envs import geometry as geo

GRID = {"torch": [1, 64, 1024, 4096], "pybullet": [1, 16]}
TARGETS = {("torch", 4096, "step"): 10e6, ("torch", 4096, "step_and_maybe_reset"): 10e6,
           ("torch", 4096, "rollout"): 10e6, ("pybullet", 1, "step"): 4e3}
KINDS = ("raw_step", "step", "step_and_maybe_reset", "rollout", "step_and_maybe_reset_torchrl", "rollout_torchrl")


def _timed(fn, steps: int, repeats: int) -> list[float]:
    fn(max(steps // 10, 5))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(steps)
        times.append(time.perf_counter() - t0)
    return times


def bench_cell(backend: str, num_envs: int, n_agents: int, repeats: int, budget_s: float) -> dict:
    env = ReachEnv(n_agents=n_agents, num_envs=num_envs, backend=backend, seed=0)
    gen = torch.Generator().manual_seed(0)
    action = (torch.rand(num_envs, n_agents, 2, generator=gen) * 2 - 1) * 0.5
    td = env.reset()
    td["agents", "action"] = action

    def raw(n):
        for _ in range(n):
            env._step(td)

    def step(n):
        for _ in range(n):
            env.step(td).pop("next")  # a preset "next" would send the step down TorchRL's merging path

    # Uniform random actions from a precomputed pool: the rollout includes auto-resets of finished envs.
    pool = torch.rand(64, num_envs, n_agents, 2, generator=gen) * 2 - 1
    counter = iter(range(10**12))
    policy = TensorDictModule(lambda obs: pool[next(counter) % 64], in_keys=[("agents", "observation")],
                              out_keys=[("agents", "action")])

    def rollout(n):
        env.rollout(n, policy, break_when_any_done=False)

    def step_and_maybe_reset(n):
        carried = env.reset()
        for i in range(n):
            carried.set(("agents", "action"), pool[i % 64])
            _, carried = env.step_and_maybe_reset(carried)

    def draws_floor() -> dict:
        """What the random draws alone cost, as generator calls: the step's target noise, plus a full reset's draws
        on the steps that reset (the arena draws for every env of the batch whatever the mask, so the stream
        depends only on the call sequence). Their sum bounds step&reset from above (``rate_cap``). ``spawn_us``
        is a typical reset's whole draw beside it: ``sample_spawn`` and ``sample_target`` for as many envs as reset
        on an average resetting step (``rows_per_reset``; the sort and shuffle run on those rows only)."""
        rng, params, shape = env._rng, env.params, (num_envs, n_agents, 2)
        carried, resetting, rows = env.reset(), 0, 0
        for i in range(200):
            carried.set(("agents", "action"), pool[i % 64])
            _, carried = env.step_and_maybe_reset(carried)
            fresh = int(env._s.steps.eq(0).sum())
            resetting, rows = resetting + bool(fresh), rows + fresh
        fraction, per_reset = resetting / 200, rows / resetting if resetting else 1.0  # none seen: time one
        reset_rows = torch.arange(max(round(per_reset), 1), device=env.device)

        def reset_draws():  # sample_spawn's two uniforms, sample_target's, the observed target's noise
            torch.rand(shape, generator=rng), torch.rand(shape, generator=rng)
            torch.rand(num_envs, 2, generator=rng)
            for _ in range(1 + params.reset_zero_step):
                torch.randn(shape, generator=rng)

        def spawn():
            geo.sample_spawn(num_envs, params, rng, env.device, rows=reset_rows)
            geo.sample_target(num_envs, params, rng, env.device, rows=reset_rows)

        per_call = lambda fn: min(_timed(lambda n: [fn() for _ in range(n)], 200, 5)) / 200  # noqa: E731
        step_s, reset_s = per_call(lambda: torch.randn(shape, generator=rng)), per_call(reset_draws)
        return {"resetting_fraction": fraction, "rows_per_reset": per_reset, "step_draws_us": step_s * 1e6,
                "reset_draws_us": reset_s * 1e6, "spawn_us": per_call(spawn) * 1e6, "rate_cap": num_envs * n_agents / (step_s + fraction * reset_s)}

    def torchrl(fn):  # the same with the mixin off: TorchRL's checked path
        def run(n):
            env.fast_step = False
            try:
                fn(n)
            finally:
                env.fast_step = True
        return run

    t0 = time.perf_counter()
    step(20)
    per_step = (time.perf_counter() - t0) / 20
    steps = max(20, int(budget_s / per_step))
    out = {"backend": backend, "num_envs": num_envs, "n_agents": n_agents, "steps": steps}
    with torch.no_grad():
        for name, fn in (("raw_step", raw), ("step", step), ("step_and_maybe_reset", step_and_maybe_reset),
                         ("rollout", rollout), ("step_and_maybe_reset_torchrl", torchrl(step_and_maybe_reset)),
                         ("rollout_torchrl", torchrl(rollout))):
            times = _timed(fn, steps, repeats)
            rates = [num_envs * n_agents * steps / t for t in times]
            out[name] = {"median": statistics.median(rates), "best": max(rates)}
        if backend == "torch":
            out["draws"] = draws_floor()
    env.close()
    return out


def draws_table(rows: list[dict]) -> str:
    lines = ["generator calls alone (torch backend): the step's noise, and a full reset's draws on the steps that "
             "reset"]
    for r in rows:
        d = r.get("draws")
        if d:
            lines.append(f"{r['num_envs']:>5} envs: {d['step_draws_us']:7.1f} us per step + {d['reset_draws_us']:7.1f} "
                         f"us per reset x {d['resetting_fraction']:.2f} of steps -> at most {d['rate_cap']:,.0f} "
                         f"agent-steps/s through step&reset (a reset of {d['rows_per_reset']:.0f} envs: spawn and "
                         f"target {d['spawn_us']:.1f} us)")
    return "\n".join(lines)


def table(rows: list[dict]) -> str:
    names = ("raw _step", "env.step", "step&reset", "rollout", "s&r TorchRL", "rollout TorchRL")
    head = f"{'backend':>8} {'envs':>5} | " + " | ".join(f"{n:>15}" for n in names) + " | targets"
    lines = [head, "-" * len(head)]
    for r in rows:
        verdicts = [f"{k} >= {t:,.0f}: {'met' if r[k]['median'] >= t else 'MISSED'}"
                    for (b, n, k), t in TARGETS.items() if (b, n) == (r["backend"], r["num_envs"])]
        cells = " | ".join(f"{r[k]['median']:>15,.0f}" for k in KINDS)
        lines.append(f"{r['backend']:>8} {r['num_envs']:>5} | {cells} | {'; '.join(verdicts)}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--budget", type=float, default=0.4, help="seconds per repeat")
    parser.add_argument("--quick", action="store_true", help="3 repeats of 0.1 s")
    parser.add_argument("--envs", type=int, nargs="+", help="only these torch batch sizes (no pybullet)")
    parser.add_argument("--out", type=Path, default=Path("bench_results/bench_env.json"))
    args = parser.parse_args()
    if args.quick:
        args.repeats, args.budget = 3, 0.1
    torch.set_num_threads(1)
    grid = {"torch": args.envs} if args.envs else GRID
    rows = [
        bench_cell(backend, n, args.agents, args.repeats, args.budget) for backend, ns in grid.items() for n in ns
    ]
    print("agent-steps/s (median of %d repeats, 1 thread, %d agents)" % (args.repeats, args.agents))
    print(table(rows))
    print(draws_table(rows))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine()}
    args.out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()

"""Env-steps/s of VMAS navigation and of the arena's torch backend, with and without a safety layer, and the
layer's share of a step.

    python scripts/bench_envs.py                      # 1, 64, 1024, 4096 envs; writes bench_results/bench_envs.json
    python scripts/bench_envs.py --quick --envs 1 64  # fewer repeats, fewer sizes

Each env batch is stepped on the lean step path of training (``safe_marl.stepping.StepPath``: uniform random
actions, the layer's correction, the env's step and the resets of finished envs), single thread. A cell is the
median over repeats of env-steps/s = ``num_envs * steps / seconds``. The layer is RSGSM's (``model="rsgsm"``, the
closed form over a constraint model of the thesis's size; its weights do not change its cost) and the joint
projection's (``model="joint"``). The layer's share of a step is ``1 - (steps/s with) / (steps/s without)``.
Goal (issue 30): RSGSM's layer costs at most 15% of a VMAS step at 1024 envs. The load average is printed beside
the table: take numbers on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from safe_marl.contract import check_safe_env
from safe_marl.envs import ReachEnv
from safe_marl.safety import ConstraintModel, JointSafetyLayer, SafetyLayer
from safe_marl.stepping import StepPath

GRID = (1, 64, 1024, 4096)
LAYERS = ("none", "rsgsm", "joint")
GOAL = ("vmas_navigation", 1024, "rsgsm", 0.15)


def make_env(family: str, num_envs: int, n_agents: int):
    if family == "vmas_navigation":
        from safe_marl.envs.vmas_tasks import SafeVmasEnv

        return SafeVmasEnv("navigation", n_agents=n_agents, num_envs=num_envs, max_steps=100, seed=0)
    return ReachEnv(n_agents=n_agents, num_envs=num_envs, backend="torch", seed=0)


def make_layer(env, kind: str):
    """An untrained layer of ``kind`` sized from ``env``'s specs (the correction costs the same whatever the
    weights)."""
    if kind == "none":
        return None
    spec = check_safe_env(env)
    low, high = spec.scalar_bounds
    model = ConstraintModel("rgsm" if kind == "joint" else kind, spec.n_agents, spec.n_signals,
                            state_dim=spec.state_dim, action_dim=spec.action_dim, position_dim=spec.position_dim)
    model.eval()
    if kind == "joint":
        return JointSafetyLayer(model, low=low, high=high, hard=spec.hard)
    return SafetyLayer(model, low=low, high=high)


def steps_per_second(env, layer, repeats: int, budget_s: float) -> float:
    """Median env-steps/s over ``repeats`` timed stretches of about ``budget_s`` seconds each."""
    path = StepPath(env, lambda obs: obs, safety=layer)
    path.reset()
    for _ in range(3):  # warm-up (first-call allocations, the layer's cached matrices)
        path.step(random=True)
    t0, n = time.perf_counter(), 0
    while time.perf_counter() - t0 < budget_s / 4 or n < 2:  # how many steps make one stretch
        path.step(random=True)
        n += 1
    per_stretch = max(2, int(n * budget_s / (time.perf_counter() - t0)))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(per_stretch):
            path.step(random=True)
        rates.append(env.num_envs * per_stretch / (time.perf_counter() - t0))
    return statistics.median(rates)


def bench(families: list[str], grid: list[int], n_agents: int, repeats: int, budget_s: float) -> list[dict]:
    rows = []
    for family in families:
        for num_envs in grid:
            env = make_env(family, num_envs, n_agents)
            rates = {kind: steps_per_second(env, make_layer(env, kind), repeats, budget_s) for kind in LAYERS}
            for kind in LAYERS:
                share = None if kind == "none" else 1 - rates[kind] / rates["none"]
                rows.append({"env": family, "num_envs": num_envs, "layer": kind, "env_steps_per_s": rates[kind],
                             "layer_share": share})
            print(f"  {family} {num_envs:>5} envs: " + ", ".join(f"{k} {rates[k]:,.0f}/s" for k in LAYERS), flush=True)
    return rows


def table(rows: list[dict]) -> str:
    head = "| env | envs | steps/s, no layer | RSGSM steps/s | RSGSM share | joint steps/s | joint share |"
    lines = [head, "|---|---:|---:|---:|---:|---:|---:|"]
    cells = {(r["env"], r["num_envs"], r["layer"]): r for r in rows}
    for env, num_envs in dict.fromkeys((r["env"], r["num_envs"]) for r in rows):
        none, rsgsm, joint = (cells[(env, num_envs, k)] for k in LAYERS)
        lines.append(f"| {env} | {num_envs} | {none['env_steps_per_s']:,.0f} | {rsgsm['env_steps_per_s']:,.0f} | "
                     f"{rsgsm['layer_share']:.0%} | {joint['env_steps_per_s']:,.0f} | {joint['layer_share']:.0%} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=4)
    parser.add_argument("--envs", type=int, nargs="+", default=list(GRID))
    parser.add_argument("--families", nargs="+", default=["vmas_navigation", "reach_torch"],
                        choices=["vmas_navigation", "reach_torch"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--budget", type=float, default=0.5, help="seconds per timed stretch")
    parser.add_argument("--quick", action="store_true", help="3 repeats of 0.15 s")
    parser.add_argument("--out", type=Path, default=Path("bench_results/bench_envs.json"))
    args = parser.parse_args()
    if any(n < 1 for n in args.envs) or args.agents < 2:
        parser.error(f"--envs must be >= 1 and --agents >= 2, got {args.envs} and {args.agents}")
    repeats, budget = (3, 0.15) if args.quick else (args.repeats, args.budget)
    torch.set_num_threads(1)
    load = os.getloadavg()
    print(f"{args.agents} agents, 1 thread, {repeats} repeats of {budget} s; load average {load[0]:.2f}")
    rows = bench(args.families, args.envs, args.agents, repeats, budget)
    print(table(rows))
    goal = next((r for r in rows if (r["env"], r["num_envs"], r["layer"]) == GOAL[:3]), None)
    if goal is not None:
        verdict = "met" if goal["layer_share"] <= GOAL[3] else "NOT met"
        print(f"goal: RSGSM's layer <= {GOAL[3]:.0%} of a VMAS navigation step at 1024 envs: "
              f"{goal['layer_share']:.1%} ({verdict})")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "agents": args.agents, "repeats": repeats, "budget_s": budget,
                                    "load_average": [load, os.getloadavg()], "machine": platform.processor()
                                    or platform.machine(), "torch": torch.__version__}, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

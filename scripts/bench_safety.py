"""Safety-layer benchmark: correction throughput, and what each layer does to a uniform random actor.

    python scripts/bench_safety.py                 # full run (100k env steps per case), bench_results/bench_safety.json
    python scripts/bench_safety.py --steps 20000   # quicker

Part 1, agent-corrections/s at batch 4096 x 2 agents x K = 6 (single thread, median of repeats): the correction
maths alone (targets on a 2-core CPU: >= 10 M/s closed form, >= 2 M/s exact), and the whole layer (constraint
model forward + correction). Part 2: a uniform random actor behind each layer for ``--steps`` env steps per case
(torch backend, auto-reset): the share of agent-steps with a violated safety signal and the largest violation
``max c_k``, hard failures (episodes ended by leaving the arena), how often the layer corrected, and
infeasible QPs. Constraint models are pre-trained
with the thesis schedule, once per (model, agent count), and shared by the solver variants.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import RandomPolicy
from tqdm.auto import tqdm

from safe_marl.envs import ReachEnv
from safe_marl.safety import (
    ConstraintModel,
    PretrainSettings,
    SafetyLayer,
    closed_form_correction,
    exact_correction,
    pretrain_constraint_model,
)
from safe_marl.safety.pretrain import data_env

TARGETS = {"closed_form": 10e6, "exact": 2e6}
CASES = [("none", None, 1), ("rasm", "closed_form", 1), ("rasm", "exact", 1), ("rsgsm", "closed_form", 1),
         ("rsgsm", "exact", 1), ("rgsm", "closed_form", 1), ("rgsm", "exact", 1), ("rgsm", "closed_form", 3),
         ("rgsm", "exact", 3)]


def rate(fn, corrections: int, repeats: int, budget: float) -> float:
    fn()
    t0 = time.perf_counter()
    fn()
    n = max(3, int(budget / max(time.perf_counter() - t0, 1e-6)))
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        rates.append(corrections * n / (time.perf_counter() - t0))
    return statistics.median(rates)


@torch.no_grad()
def throughput(repeats: int, budget: float) -> dict:
    gen = torch.Generator().manual_seed(0)
    batch, n, k = 4096, 2, 6
    # Arena-like scales: g ~ dt, signals within a step's reach. "feasible": every QP has a solution in the
    # bounds (the common case); "hard": half of the rows are infeasible and take the least-violation path.
    mu = torch.rand(batch, n, 2, generator=gen) * 2 - 1
    g = torch.randn(batch, n, k, 2, generator=gen) * 0.01
    c = torch.rand(batch, n, k, generator=gen) * 0.02 - 0.02
    c_hard = torch.rand(batch, n, k, generator=gen) * 0.03 - 0.02
    state = torch.rand(batch, n, 4, generator=gen)
    share = (~exact_correction(mu, g, c_hard).feasible).float().mean().item()
    out = {
        "maths/closed_form": rate(lambda: closed_form_correction(mu, g, c), batch * n, repeats, budget),
        "maths/exact": rate(lambda: exact_correction(mu, g, c), batch * n, repeats, budget),
        f"maths/exact ({share:.0%} infeasible)": rate(lambda: exact_correction(mu, g, c_hard), batch * n, repeats,
                                                      budget),
    }
    for kind, solver, iters in CASES[1:]:
        layer = SafetyLayer(ConstraintModel(kind, n, k), solver, iterations=iters)
        out[f"layer/{kind}{iters if kind == 'rgsm' else ''}/{solver}"] = rate(
            lambda layer=layer: layer.correct(mu, state, c), batch * n, repeats, budget
        )
    return out


@torch.no_grad()
def random_actor(layer: SafetyLayer | None, n_agents: int, steps: int, num_envs: int, seed: int) -> dict:
    env = ReachEnv(n_agents=n_agents, num_envs=num_envs, seed=seed)
    policy = RandomPolicy(env.full_action_spec)
    if layer is not None:
        policy = TensorDictSequential(policy, layer)
    data = env.rollout(-(-steps // num_envs), policy, break_when_any_done=False)
    nxt = data["next"]
    out = {
        "env_steps": data.numel(),
        "violation_rate": (nxt["agents", "cost"] > 0).float().mean().item(),
        "max_violation": nxt["agents", "constraint"].max().clamp_min(0).item(),
        "failures": int(nxt["terminated"].sum()),
        "episodes": int(nxt["done"].sum()),
    }
    if layer is not None:
        out["correction_rate"] = (data["agents", "safety", "correction"] > 1e-6).float().mean().item()
        out["infeasible"] = int(data["agents", "safety", "infeasible"].sum())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000, help="env steps per random-actor case")
    parser.add_argument("--num-envs", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--budget", type=float, default=0.3, help="seconds per throughput repeat")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench_results/bench_safety.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    speed = throughput(args.repeats, args.budget)
    print("agent-corrections/s at batch 4096 x 2 agents x K=6 (median, 1 thread)")
    for name, value in speed.items():
        solver = name.rsplit("/", 1)[-1]
        target = f"  target >= {TARGETS[solver]:,.0f}: {'met' if value >= TARGETS[solver] else 'MISSED'}" \
            if solver in TARGETS and name.startswith("maths") else ""
        print(f"  {name:<26} {value:>14,.0f}{target}")

    settings = PretrainSettings(seed=args.seed)
    rows, models = [], {}
    bar = tqdm([(n, *case) for n in (1, 2) for case in CASES], desc="random actor")
    for n_agents, kind, solver, iters in bar:
        bar.set_postfix(case=f"{n_agents}ag {kind} {solver} n={iters}")
        layer = None
        if kind != "none":
            if (kind, n_agents) not in models:
                model = ConstraintModel(kind, n_agents, 4 + 2 * (n_agents - 1))
                env = ReachEnv(n_agents=n_agents, seed=args.seed)
                log = pretrain_constraint_model(model, data_env(env, settings), settings, progress=False)
                models[(kind, n_agents)] = (model.eval(), log.eval[-1])
            layer = SafetyLayer(models[(kind, n_agents)][0], solver, iterations=iters)
        result = random_actor(layer, n_agents, args.steps, args.num_envs, args.seed + 1)
        if kind != "none":
            result["pretrain_eval_mse"] = models[(kind, n_agents)][1]
        rows.append({"agents": n_agents, "model": kind, "solver": solver, "iterations": iters, **result})

    print(f"\nuniform random actor, {args.steps:,} env steps per case (torch backend)")
    head = (f"{'agents':>6} {'model':>6} {'n':>2} {'solver':>11} | {'violating agent-steps':>21} | "
            f"{'max c_k':>7} | {'failures':>8} | {'episodes':>8} | {'corrected':>9} | {'infeasible':>10}")
    print(head + "\n" + "-" * len(head))
    for r in rows:
        print(f"{r['agents']:>6} {r['model']:>6} {r['iterations']:>2} {str(r['solver'] or '-'):>11} | "
              f"{r['violation_rate']:>21.4%} | {r['max_violation']:>7.4f} | {r['failures']:>8} | {r['episodes']:>8} | "
              f"{r.get('correction_rate', 0):>9.2%} | {r.get('infeasible', 0):>10}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"throughput": speed, "random_actor": rows}, indent=2))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()

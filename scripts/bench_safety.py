"""Safety-layer benchmark: correction throughput, and what each layer does to a uniform random actor.

    python scripts/bench_safety.py                      # default run, bench_results/bench_safety.json
    python scripts/bench_safety.py --steps 100000 --thesis-pretrain   # the full table (slow)

Part 1, agent-corrections/s at batch 4096 (single thread, median of repeats): the per-agent correction maths at
2 agents x K = 6 (targets on a 2-core CPU: >= 10 M/s closed form, >= 2 M/s exact), the whole per-agent layers,
and the joint layer with the analytic model for 2 and 8 agents on arena states (target >= 2 M/s at 2 agents).
The per-agent exact solver doubles as a gauge of how loaded the machine is: compare the joint rate with it.
Part 2: a uniform random actor behind every layer (none, rasm, rsgsm, rgsm, rgsm^3, joint) x signal model
(learned, analytic) x solver, for 1, 2, 4 and 8 agents, ``--steps`` env steps per case (torch backend,
auto-reset): hard failures (episodes ended by leaving the arena), violations by depth (share of agent-steps with a
signal above 1e-3 and above 1e-2, the largest signal), the share of infeasible corrections, how often the layer
corrected, and the layer's agent-corrections/s in the rollout. Learned models are pre-trained briefly by default
(``--thesis-pretrain``: the thesis schedule), once per (model, agent count); ``joint`` uses ``rgsm``'s model.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs.utils import RandomPolicy
from tqdm.auto import tqdm

from safe_marl.envs import ReachEnv
from safe_marl.safety import (
    AnalyticSignalModel,
    ConstraintModel,
    JointSafetyLayer,
    PretrainSettings,
    SafetyLayer,
    closed_form_correction,
    exact_correction,
    pretrain_constraint_model,
)
from safe_marl.safety.pretrain import data_env

TARGETS = {"closed_form": 10e6, "exact": 2e6}
TARGETS["joint"] = 2e6
CASES = [("none", None, 1), ("rasm", "closed_form", 1), ("rasm", "exact", 1), ("rsgsm", "closed_form", 1),
         ("rsgsm", "exact", 1), ("rgsm", "closed_form", 1), ("rgsm", "exact", 1), ("rgsm", "closed_form", 3),
         ("rgsm", "exact", 3), ("joint", "joint", 1)]
AGENT_COUNTS = (1, 2, 4, 8)
SHORT_PRETRAIN = dict(epochs=3, steps_per_epoch=3000, eval_steps=500)


STAT = statistics.median  # --best: max over repeats, for a shared machine whose load only ever slows a repeat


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
    return STAT(rates)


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
    for kind, solver, iters in CASES[1:-1]:
        layer = SafetyLayer(ConstraintModel(kind, n, k), solver, iterations=iters)
        out[f"layer/{kind}{iters if kind == 'rgsm' else ''}/{solver}"] = rate(
            lambda layer=layer: layer.correct(mu, state, c), batch * n, repeats, budget
        )
    for n_agents in (2, 8):
        # arena states a random actor reaches behind the layer (agents at the walls and close to each other)
        env = ReachEnv(n_agents=n_agents, num_envs=batch, seed=0)
        layer = JointSafetyLayer(AnalyticSignalModel("rgsm", n_agents, env.params.dt), dedupe=True)
        data = env.rollout(20, TensorDictSequential(RandomPolicy(env.full_action_spec), layer),
                           break_when_any_done=False)
        # contiguous, as the env hands them to the layer (a slice of the rollout would be strided)
        st, sig = data["agents", "state"][:, -1].contiguous(), data["agents", "constraint"][:, -1].contiguous()
        prop = torch.rand(batch, n_agents, 2, generator=gen) * 2 - 1
        reps = repeats if n_agents <= 4 else 1
        out[f"layer/joint/analytic/{n_agents} agents"] = rate(
            lambda layer=layer, st=st, sig=sig, prop=prop: layer.correct(prop, st, sig), batch * n_agents, reps,
            budget,
        )
    return out


class Timed(TensorDictModuleBase):
    """Wraps a layer and adds up the seconds spent in it."""

    def __init__(self, layer):
        super().__init__()
        self.layer, self.seconds = layer, 0.0
        self.in_keys, self.out_keys = layer.in_keys, layer.out_keys

    def forward(self, td):
        t0 = time.perf_counter()
        out = self.layer(td)
        self.seconds += time.perf_counter() - t0
        return out


@torch.no_grad()
def random_actor(layer, n_agents: int, steps: int, num_envs: int, seed: int) -> dict:
    env = ReachEnv(n_agents=n_agents, num_envs=num_envs, seed=seed)
    policy = RandomPolicy(env.full_action_spec)
    timed = None
    if layer is not None:
        timed = Timed(layer)
        policy = TensorDictSequential(policy, timed)
    data = env.rollout(-(-steps // num_envs), policy, break_when_any_done=False)
    nxt = data["next"]
    depth = nxt["agents", "constraint"].amax(-1)  # (B, T, N): the deepest signal of each agent-step
    out = {
        "env_steps": data.numel(),
        "failures": int(nxt["terminated"].sum()),
        "episodes": int(nxt["done"].sum()),
        "violation_rate": (depth > 0).float().mean().item(),
        "violation_1e-3": (depth > 1e-3).float().mean().item(),
        "violation_1e-2": (depth > 1e-2).float().mean().item(),
        "max_violation": depth.max().clamp_min(0).item(),
    }
    if layer is not None:
        out["correction_rate"] = (data["agents", "safety", "correction"] > 1e-6).float().mean().item()
        out["infeasible"] = int(data["agents", "safety", "infeasible"].sum())
        out["infeasible_share"] = data["agents", "safety", "infeasible"].float().mean().item()
        out["corrections_per_s"] = data.numel() * n_agents / max(timed.seconds, 1e-9)
    return out


def make_layer(kind: str, solver: str, iters: int, signal: str, n_agents: int, models: dict):
    if signal == "analytic":
        dt = ReachEnv(n_agents=n_agents, num_envs=1).params.dt
        model = AnalyticSignalModel("rgsm" if kind == "joint" else kind, n_agents, dt)
    else:
        model = models[("rgsm" if kind == "joint" else kind, n_agents)][0]
    if kind == "joint":
        return JointSafetyLayer(model, dedupe=signal == "analytic")
    return SafetyLayer(model, solver, iterations=iters)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000, help="env steps per random-actor case")
    parser.add_argument("--num-envs", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--budget", type=float, default=0.3, help="seconds per throughput repeat")
    parser.add_argument("--agents", type=int, nargs="+", default=list(AGENT_COUNTS))
    parser.add_argument("--thesis-pretrain", action="store_true", help="pre-train learned models on the thesis "
                        "schedule (10 x 6000 steps) instead of the short default (3 x 3000)")
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--skip-random-actor", action="store_true")
    parser.add_argument("--best", action="store_true", help="throughput: best repeat instead of the median")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("bench_results/bench_safety.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    global STAT
    STAT = max if args.best else statistics.median

    speed = {} if args.skip_throughput else throughput(args.repeats, args.budget)
    if speed:
        stat = "best" if args.best else "median"
        print(f"agent-corrections/s at batch 4096 (2 agents x K=6 unless named; {stat} of repeats, 1 thread)")
    for name, value in speed.items():
        solver = "joint" if "/joint/" in name and name.endswith("2 agents") else name.rsplit("/", 1)[-1]
        target = f"  target >= {TARGETS[solver]:,.0f}: {'met' if value >= TARGETS[solver] else 'MISSED'}" \
            if solver in TARGETS and (name.startswith("maths") or solver == "joint") else ""
        print(f"  {name:<32} {value:>14,.0f}{target}")

    settings = PretrainSettings(seed=args.seed, **({} if args.thesis_pretrain else SHORT_PRETRAIN))
    rows, models = [], {}
    cases = [(n, signal, *case) for n in args.agents for case in CASES
             for signal in (("-",) if case[0] == "none" else ("learned", "analytic"))]
    bar = tqdm([] if args.skip_random_actor else cases, desc="random actor")
    for n_agents, signal, kind, solver, iters in bar:
        bar.set_postfix(case=f"{n_agents}ag {kind} {signal} {solver} n={iters}")
        layer, base = None, "rgsm" if kind == "joint" else kind
        if kind != "none":
            if signal == "learned" and (base, n_agents) not in models:
                model = ConstraintModel(base, n_agents, 4 + 2 * (n_agents - 1))
                env = ReachEnv(n_agents=n_agents, seed=args.seed)
                log = pretrain_constraint_model(model, data_env(env, settings), settings, progress=False)
                models[(base, n_agents)] = (model.eval(), log.eval[-1])
            layer = make_layer(kind, solver, iters, signal, n_agents, models)
        result = random_actor(layer, n_agents, args.steps, args.num_envs, args.seed + 1)
        if signal == "learned":
            result["pretrain_eval_mse"] = models[(base, n_agents)][1]
        rows.append({"agents": n_agents, "model": kind, "signal_model": signal, "solver": solver,
                     "iterations": iters, **result})

    print(f"\nuniform random actor, {args.steps:,} env steps per case (torch backend); "
          f"learned models pre-trained {settings.epochs} x {settings.steps_per_epoch} steps")
    head = (f"{'N':>2} {'model':>6} {'n':>1} {'signal':>8} {'solver':>11} | {'failures':>8} | {'>1e-3':>7} | "
            f"{'>1e-2':>7} | {'max c_k':>7} | {'infeasible':>10} | {'corrected':>9} | {'corr/s':>10}")
    print(head + "\n" + "-" * len(head))
    for r in rows:
        print(f"{r['agents']:>2} {r['model']:>6} {r['iterations']:>1} {r['signal_model']:>8} "
              f"{str(r['solver'] or '-'):>11} | {r['failures']:>8} | {r['violation_1e-3']:>7.2%} | "
              f"{r['violation_1e-2']:>7.2%} | {r['max_violation']:>7.4f} | {r.get('infeasible_share', 0):>10.2%} | "
              f"{r.get('correction_rate', 0):>9.2%} | {r.get('corrections_per_s', 0):>10,.0f}")
    if args.skip_random_actor and args.out.exists():  # keep the table of an earlier run
        rows = json.loads(args.out.read_text()).get("random_actor", [])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"throughput_stat": "best" if args.best else "median", "steps": args.steps, "num_envs": args.num_envs,
            "pretrain": {"epochs": settings.epochs, "steps_per_epoch": settings.steps_per_epoch}, "threads": 1}
    args.out.write_text(json.dumps({"meta": meta, "throughput": speed, "random_actor": rows}, indent=2))
    print(f"written {args.out}")


if __name__ == "__main__":
    main()

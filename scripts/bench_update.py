"""Time of one learner update (every agent, batch 256, thesis networks), on one and on two threads.

    python scripts/bench_update.py            # full grid, writes bench_results/bench_update.json
    python scripts/bench_update.py --quick    # fewer repeats, for a smoke run

Rows: iddpg and maddpg, update_order critic_first and simultaneous, N = 2, 4, 8 agents, with the fused update
(hand-written backward, Adam fused=True: the default) and, for N = 2, Adam foreach=True beside it. The
reference rows, on the same machine and batch: ``loss_torchrl`` is the ``loss=torchrl`` learner (TorchRL's
DDPGLoss + SoftUpdate + torch Adam, iddpg; and TD3Loss for td3, two critics per agent, the actor every second
update) and ``autograd_fused`` the same stacked losses through autograd. Each cell: median and min over repeats of wall ms
per update, and the process's CPU ms (less sensitive to a shared machine). Target: <= 3 ms for two agents.

The last rows run the default update on two threads (``update_threads``, what a single run uses on this
2-core machine). The floor line counts the update's matmul FLOPs (from the network sizes) and divides them by
this machine's rate on the thesis critic's 128x128 layer: what the arithmetic alone costs, at 1 and 2 threads.
The calls floor is the same update at batch 1: its ~100 calls with next to no arithmetic. Their sum bounds the
two-thread update from below, before any elementwise work (activations, ReLU masks, bias sums, Adam, polyak).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from safe_marl.algorithms import DDPGAgents, DDPGSettings, TD3Agents, TD3Settings, TorchRLAgents
from safe_marl.algorithms.flops import matmul_rate, update_flops
from safe_marl.algorithms.torchrl_learner import as_batch
from safe_marl.algorithms.update import actor_loss, critic_loss, polyak_update, td_target
from safe_marl.envs import ReachEnv
from safe_marl.training.trainer import torch_threads

BATCH = 256
TARGET_MS = 3.0


def make_batch(env: ReachEnv, m: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    n, d = env.n_agents, env.full_observation_spec_unbatched["agents", "observation"].shape[-1]
    return (torch.rand(m, n, d, generator=g), torch.rand(m, n, 2, generator=g) * 2 - 1,
            torch.rand(m, n, 1, generator=g), torch.rand(m, n, d, generator=g),
            torch.rand(m, n, 1, generator=g) < 0.01)


def timed(step, updates: int, repeats: int) -> dict:
    for _ in range(max(updates // 5, 10)):
        step()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(updates):
            step()
        wall.append((time.perf_counter() - t0) / updates * 1e3)
        cpu.append((time.process_time() - c0) / updates * 1e3)
    return {"ms_median": statistics.median(wall), "ms_min": min(wall), "cpu_ms_median": statistics.median(cpu)}


def fused_cell(n_agents: int, algo: str, order: str, adam: str, updates: int, repeats: int,
               batch: int = BATCH) -> dict:
    env = ReachEnv(n_agents=n_agents, num_envs=1, seed=0)
    settings = DDPGSettings(centralised=algo == "maddpg", update_order=order, batch_size=batch)
    agents = DDPGAgents(env, settings)
    if adam == "foreach":
        agents.actor_optimiser = torch.optim.Adam([agents.flat_buffers[0][0]], lr=settings.actor_lr, foreach=True)
        agents.critic_optimiser = torch.optim.Adam([agents.flat_buffers[0][1]], lr=settings.critic_lr, foreach=True)
    data = make_batch(env, batch)
    return timed(lambda: agents.update_tensors(*data), updates, repeats)


def autograd_cell(n_agents: int, updates: int, repeats: int) -> dict:
    """The same losses (``safe_marl.algorithms.update``) through autograd: the hand-written backward's baseline."""
    env = ReachEnv(n_agents=n_agents, num_envs=1, seed=0)
    agents = DDPGAgents(env, DDPGSettings(batch_size=BATCH))
    actor, critic = agents._actor_params, agents._critic_params
    mask = agents.critic.module.block_mask
    actor_opt = torch.optim.Adam(actor, lr=1e-3, fused=True)
    critic_opt = torch.optim.Adam(critic, lr=1e-3, fused=True)
    obs, action, reward, next_obs, terminated = make_batch(env, BATCH)

    def step():
        for p in actor + critic:
            p.grad = None
        target = td_target(agents.actor_target.flat_params(), agents.critic_target.flat_params(), reward, next_obs,
                           terminated, 0.99, False)
        critic_loss(critic, mask, obs, action, target, "smooth_l1", False).sum().backward()
        critic_opt.step()
        actor_loss(actor, [p.detach() for p in critic], obs, action, False).sum().backward()
        actor_opt.step()
        polyak_update(agents.flat_buffers[1], agents.flat_buffers[0], 0.995)

    return timed(step, updates, repeats)


def torchrl_cell(n_agents: int, algo: str, updates: int, repeats: int) -> dict:
    """``loss=torchrl``'s update (:class:`TorchRLAgents`: DDPGLoss, SoftUpdate, torch Adam; or TD3Loss)."""
    env = ReachEnv(n_agents=n_agents, num_envs=1, seed=0)
    agents = (TD3Agents(env, TD3Settings(batch_size=BATCH)) if algo == "td3"
              else TorchRLAgents(env, DDPGSettings(batch_size=BATCH, centralised=algo == "maddpg")))
    batch = as_batch(*make_batch(env, BATCH))
    return timed(lambda: agents.learn(batch), updates, repeats)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer updates and repeats")
    parser.add_argument("--out", type=Path, default=Path("bench_results/bench_update.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    updates, repeats = (20, 3) if args.quick else (50, 5)
    rows = []
    print(f"{'impl':<28}{'algo':<8}{'order':<14}{'N':>3}{'thr':>4}{'ms med':>9}{'ms min':>9}{'cpu ms':>9}")

    def record(impl, algo, order, n, cell, threads=1):
        rows.append({"impl": impl, "algo": algo, "update_order": order, "n_agents": n, "threads": threads, **cell})
        print(f"{impl:<28}{algo:<8}{order:<14}{n:>3}{threads:>4}{cell['ms_median']:>9.2f}{cell['ms_min']:>9.2f}"
              f"{cell['cpu_ms_median']:>9.2f}", flush=True)

    for algo in ("iddpg", "td3"):
        record("loss_torchrl", algo, "critic_first", 2, torchrl_cell(2, algo, updates, repeats))
    record("autograd_fused", "iddpg", "critic_first", 2, autograd_cell(2, updates, repeats))
    for n in (2, 4, 8):
        for algo in ("iddpg", "maddpg"):
            for order in ("critic_first", "simultaneous"):
                for adam in ("fused", "foreach") if n == 2 else ("fused",):
                    cell = fused_cell(n, algo, order, adam, updates, repeats)
                    record(f"fused_update/adam_{adam}", algo, order, n, cell)
    with torch_threads(2):
        for algo in ("iddpg", "maddpg"):
            record("fused_update/adam_fused", algo, "critic_first", 2,
                   fused_cell(2, algo, "critic_first", "fused", updates, repeats), threads=2)

    def pick(threads: int) -> dict:
        return next(r for r in rows if r["impl"] == "fused_update/adam_fused" and r["n_agents"] == 2
                    and r["algo"] == "iddpg" and r["update_order"] == "critic_first" and r["threads"] == threads)

    default, two = pick(1), pick(2)
    reference = rows[0]
    flops = update_flops(DDPGAgents(ReachEnv(n_agents=2, num_envs=1, seed=0), DDPGSettings(batch_size=BATCH)), BATCH)
    rates = {t: matmul_rate(t) for t in (1, 2)}
    floors = {t: flops / rates[t] * 1e3 for t in (1, 2)}
    # batch 1: every call of the update with next to no arithmetic, i.e. what its ~100 calls cost by themselves
    with torch_threads(2):
        calls_ms = fused_cell(2, "iddpg", "critic_first", "fused", updates * 5, repeats, batch=1)["ms_median"]
    summary = {"target_ms": TARGET_MS, "default_ms_median": default["ms_median"],
               "two_threads_ms_median": two["ms_median"],
               "meets_target": min(default["ms_median"], two["ms_median"]) <= TARGET_MS,
               "speedup_vs_torchrl": reference["ms_median"] / default["ms_median"],
               "update_matmul_mflop": flops / 1e6, "matmul_gflops": {str(t): r / 1e9 for t, r in rates.items()},
               "matmul_floor_ms": {str(t): f for t, f in floors.items()}, "calls_floor_ms": calls_ms,
               "floor_two_threads_ms": calls_ms + floors[2]}
    print(f"two agents, iddpg, critic_first: {default['ms_median']:.2f} ms per update on 1 thread, "
          f"{two['ms_median']:.2f} ms on 2 (target <= {TARGET_MS} ms); {summary['speedup_vs_torchrl']:.1f}x the "
          f"loss=torchrl update (DDPGLoss) on this machine")
    print(f"matmul floor: {flops / 1e6:.0f} MFLOP per update at {rates[1] / 1e9:.1f} GFLOP/s (1 thread) = "
          f"{floors[1]:.2f} ms, at {rates[2] / 1e9:.1f} GFLOP/s (2 threads) = {floors[2]:.2f} ms")
    print(f"calls floor: the same update at batch 1 (its calls, next to no arithmetic) takes {calls_ms:.2f} ms; "
          f"calls + matmuls on 2 threads = {calls_ms + floors[2]:.2f} ms, before any elementwise work")
    result = {"batch_size": BATCH, "threads": 1, "machine": platform.processor() or platform.machine(),
              "torch": torch.__version__, "rows": rows, "summary": summary}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()

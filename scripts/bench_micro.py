"""The per-call costs that the library's hot paths avoid, measured here instead of quoted in its comments.

    python scripts/bench_micro.py            # every pair, median microseconds per call, one thread
    python scripts/bench_micro.py --quick    # fewer calls, for a smoke run

Each line times what a comment in ``safe_marl`` says is avoided (the slow way) against what the code does (the
fast way), on the sizes the code runs at, and names the place. The numbers go stale with every torch release and
differ per machine: rerun this script rather than trusting a remembered figure.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase

from safe_marl.algorithms import DDPGAgents, DDPGSettings, KeyModule
from safe_marl.algorithms.adam import adam_step
from safe_marl.envs import ReachEnv
from safe_marl.training.replay import ReplayBuffer


def per_call_us(fn: Callable[[], object], calls: int, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean microseconds per call over ``calls`` calls (after a warm-up)."""
    for _ in range(max(calls // 10, 1)):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - t0) / calls * 1e6)
    return statistics.median(times)


def pairs(calls: int) -> list[tuple[str, str, Callable, Callable, int]]:
    """``(where, what, slow, fast, calls)`` for every measured pair."""
    out = []
    x, two = torch.rand(20, 2, 2), torch.tensor(2.0)
    out.append(("envs/geometry.py, stepping.py", "x * 2.0 (Python number) vs x * t (0-dim tensor made once)",
                lambda: x.mul(2.0), lambda: x.mul(two), calls))
    layer = torch.nn.Module()
    layer.add_module("model", torch.nn.Linear(2, 2))
    out.append(("safety/layer.py, safety/model.py", "Module.__getattr__ vs the _modules dict",
                lambda: layer.model, lambda: layer._modules["model"], calls))
    state = type("State", (), {})()
    out.append(("envs/reach.py", "a Module attribute write (__setattr__) vs a plain object's",
                lambda: setattr(layer, "flag", True), lambda: setattr(state, "flag", True), calls))
    def no_grad_block():
        with torch.no_grad():
            return None
    out.append(("algorithms/ddpg.py", "a torch.no_grad() block vs none (gradients already off)",
                no_grad_block, lambda: None, calls))
    decorated = torch.inference_mode()(lambda: None)

    def block():
        with torch.inference_mode():
            return None
    out.append(("stepping.py", "@torch.inference_mode() wrapper vs a with-block", decorated, block, calls))

    env = ReachEnv(n_agents=2, num_envs=1, seed=0)
    agents = DDPGAgents(env, DDPGSettings(batch_size=256))
    obs = torch.rand(1, 2, env.params.obs_dim)
    out.append(("algorithms/ddpg.py", "walking the modules for their tensors vs the list kept at construction",
                lambda: (agents.actor_target.flat_params(), agents.critic_target.flat_params()),
                lambda: agents._target_params, calls))
    td = TensorDict({"agents": {"observation": obs}}, batch_size=[1])
    actor = agents.actor.module
    plain = TensorDictModule(actor, in_keys=[("agents", "observation")], out_keys=[("agents", "action")])
    lean = KeyModule(actor, [("agents", "observation")], ("agents", "action"))
    assert isinstance(lean, TensorDictModuleBase)
    out.append(("algorithms/modules.py", "TensorDictModule vs KeyModule (the actor at one env)",
                lambda: plain(td), lambda: lean(td), calls // 4))
    out.append(("algorithms/ddpg.py", "the actor module's forward vs DDPGAgents.act at one env, in no_grad",
                lambda: _in_no_grad(actor, obs), lambda: _in_no_grad(agents.act, obs), calls // 4))
    grads = [torch.randn_like(p) for p in agents.flat_buffers[0]]
    for p, g in zip(agents.flat_buffers[0], grads):
        p.grad = g
    agents.critic_optimiser.step()  # Adam's state exists from here on: adam_step's direct path applies
    out.append(("algorithms/adam.py", "Adam(fused=True).step() vs adam_step (the critic's flat buffer)",
                agents.critic_optimiser.step, lambda: adam_step(agents.critic_optimiser), calls // 4))

    n, d = 2, env.params.obs_dim
    buffer = ReplayBuffer(100_000, n, d)
    fields = (torch.rand(20, n, d), torch.rand(20, n, 2), torch.rand(20, n, 1), torch.rand(20, n, d),
              torch.zeros(20, n, 1, dtype=torch.bool), torch.zeros(20, n, 1, dtype=torch.bool))
    for _ in range(2000):
        buffer.extend(*fields)
    separate = [torch.rand(100_000, n, w) for w in (d, 2, 1, d, 1, 1)]
    index = torch.randint(0, 40_000, (256,))
    out.append(("training/replay.py", "six gathers (one per field) vs one gather per storage (256 rows)",
                lambda: [t.index_select(0, index) for t in separate], lambda: buffer.sample(256), calls // 4))
    storage = torch.rand(256, n, 2 * d + 3)
    widths = [d, 2, 1, d]
    out.append(("training/replay.py", "Tensor.split vs split_with_sizes",
                lambda: storage[..., : 2 * d + 3].split(widths, -1), lambda: storage.split_with_sizes(widths, -1),
                calls))

    k = 4 + 2 * (n - 1)
    cols = n * k + 4 * n
    positive, count_map = torch.rand(4096, cols), torch.rand(cols, n + 1)
    count_map_t = count_map.t().contiguous()
    out.append(("envs/geometry.py", "(4096, NK + 4N) @ (NK + 4N, N + 1) vs the transposed product",
                lambda: positive @ count_map, lambda: (count_map_t @ positive.t()).t(), calls // 4))
    big = ReachEnv(n_agents=2, num_envs=4096, seed=0, backend="torch")
    big.reset()
    done = torch.rand(4096, 1) < 0.02
    reset_in = TensorDict({"_reset": done}, batch_size=[4096])
    out.append(("envs/reach.py", "resetting every one of 4096 envs (then merging) vs the done rows only",
                lambda: big._reset(TensorDict({"_reset": torch.ones(4096, 1, dtype=torch.bool)}, batch_size=[4096])),
                lambda: big.reset_rows(reset_in["_reset"]), max(calls // 50, 5)))
    return out


def _in_no_grad(fn, x):
    with torch.no_grad():
        return fn(x)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls per timing (a smoke run)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    calls = 200 if args.quick else 5000
    print(f"torch {torch.__version__}, 1 thread; median microseconds per call (slow -> fast)")
    for where, what, slow, fast, n in pairs(calls):
        s, f = per_call_us(slow, n), per_call_us(fast, n)
        print(f"{s:10.2f} -> {f:8.2f} us  ({s / max(f, 1e-9):5.1f}x)  {what}  [{where}]")


if __name__ == "__main__":
    main()

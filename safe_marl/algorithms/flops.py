"""What an update must cost at least: its matmul FLOPs, and this machine's matmul rate to divide them by."""

from __future__ import annotations

import time

import torch

from safe_marl.algorithms.ddpg import DDPGAgents


def update_flops(agents: DDPGAgents, m: int) -> float:
    """Matmul FLOPs of one fused update of every agent on a batch of ``m`` transitions.

    With ``F`` a network's forward (``2 N m sum in*out``) and ``F'`` the same without its first layer: the critic
    runs 3 forwards (TD target, critic loss, actor loss), one weight-gradient pass ``F`` and two input-gradient
    passes ``F'`` (plus the action rows of its first layer); the actor 2 forwards, one ``F`` and one ``F'``.
    """
    def forward(params):
        weights = params[0::2]  # (N, in, out) weights, each followed by its bias
        return [2.0 * w.shape[0] * m * w.shape[1] * w.shape[2] for w in weights]

    critic, actor = forward(agents._critic_params), forward(agents._actor_params)
    act_rows = agents.critic.module.act_in / agents._critic_params[0].shape[1]
    return 4 * sum(critic) + 2 * sum(critic[1:]) + act_rows * critic[0] + 3 * sum(actor) + sum(actor[1:])


def matmul_rate(threads: int = 1, n_agents: int = 2, m: int = 256, width: int = 128, calls: int = 200,
                repeats: int = 5) -> float:
    """FLOP/s of ``bmm`` on the thesis critic's widest layer, ``(N, m, 128) @ (N, 128, 128)``, on ``threads``
    torch threads: the best of ``repeats`` blocks of ``calls`` products (the peak, not a loaded average)."""
    x, w = torch.randn(n_agents, m, width), torch.randn(n_agents, width, width)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for _ in range(calls // 5):
            torch.bmm(x, w)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(calls):
                torch.bmm(x, w)
            best = min(best, (time.perf_counter() - t0) / calls)
    finally:
        torch.set_num_threads(before)
    return 2.0 * n_agents * m * width * width / best

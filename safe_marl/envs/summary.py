"""Readable summaries of collected arena data."""

from __future__ import annotations

from tensordict import TensorDictBase


def summarise_rollout(data: TensorDictBase) -> str:
    """A small table of episodes, rewards, violations and failures of a rollout ``(B, T)``.

    Violations count agent-steps with at least one safety signal ``> 0``; failures count episodes ended by a
    hard failure (``terminated``); truncations count episodes that reached ``max_steps``.
    """
    nxt = data["next"]
    reward = nxt["agents", "reward"].squeeze(-1)  # (B, T, N)
    cost = nxt["agents", "cost"].squeeze(-1)
    episodes = int(nxt["done"].sum())
    lines = [
        f"episodes finished: {episodes}  (failures: {int(nxt['terminated'].sum())}, "
        f"truncations: {int(nxt['truncated'].sum())})",
        f"{'agent':>5} | {'mean reward/step':>16} | {'violating steps':>15} | {'violated signals':>16}",
    ]
    steps = reward.shape[0] * reward.shape[1]
    for i in range(reward.shape[-1]):
        violating = int((cost[..., i] > 0).sum())
        lines.append(
            f"{i:>5} | {reward[..., i].mean().item():>16.4f} | {violating:>7} ({violating / steps:5.1%}) "
            f"| {int(cost[..., i].sum()):>16}"
        )
    return "\n".join(lines)

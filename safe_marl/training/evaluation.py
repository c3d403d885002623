"""Noise-free evaluation of a policy (the safety layer stays on)."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_marl.envs import ReachEnv
from safe_marl.training.episodes import EpisodeTracker


@torch.no_grad()
def evaluate(env: ReachEnv, policy: TensorDictModuleBase, steps: int, seed: int) -> dict[str, float]:
    """Run ``policy`` deterministically for ``steps`` env steps (split over the env batch) from a fresh reset.

    Returns ``eval/episode_reward/agent_i`` and ``eval/episode_length`` (means over finished episodes),
    ``eval/action_magnitude/agent_i`` (mean ``||a||`` per step), ``eval/violations`` (agent-steps with a
    violated signal per env step) and ``eval/failures`` (episodes ended by a hard failure).
    """
    env.set_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        data = env.rollout(-(-steps // env.num_envs), policy, break_when_any_done=False)
    returns, lengths = EpisodeTracker(env.num_envs, env.n_agents, env.device).update(data)
    out: dict[str, float] = {}
    if lengths.numel():
        out.update({f"eval/episode_reward/agent_{i}": returns[:, i].mean().item() for i in range(env.n_agents)})
        out["eval/episode_length"] = lengths.float().mean().item()
    magnitude = data["agents", "action"].norm(dim=-1)  # (B, T, N)
    out.update({f"eval/action_magnitude/agent_{i}": magnitude[..., i].mean().item() for i in range(env.n_agents)})
    violating = (data["next", "agents", "cost"] > 0).squeeze(-1)
    out["eval/violations"] = violating.sum().item() / data.numel()
    out["eval/failures"] = float(data["next", "terminated"].sum().item())
    return out

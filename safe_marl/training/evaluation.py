"""Noise-free evaluation of a policy on the lean step path (the safety layer stays on)."""

from __future__ import annotations

import warnings

import torch

from safe_marl.training.episodes import CostUnits, EpisodeTracker
from safe_marl.training.loop import StepPath


@torch.no_grad()
def evaluate(path: StepPath, steps: int, seed: int | None, prefix: str = "eval", explore: bool = False,
             cost_units: bool = False) -> dict[str, float]:
    """Run ``path``'s policy deterministically (with ``explore``: plus its exploration noise) for ``steps`` env
    steps (split over its env batch) from a fresh reset.

    ``seed`` reseeds the env's generator first; ``None`` draws on from where it is (the training env, evaluated
    as the original code did, DESIGN §6 row 21). ``prefix`` names the metrics (``eval/...``). Returns (means over
    the episodes that ended within the steps):

    - ``eval/episode_reward/agent_i``, ``eval/episode_length``;
    - ``eval/action_abs_mean/agent_i``: per episode the mean over its steps of ``mean_d |a_d|`` of the executed
      (corrected) action, then the mean over episodes (the thesis code's metric, DESIGN §6 row 16);

    and over every step: ``eval/action_magnitude/agent_i`` (mean ``||a||``), ``eval/violations`` (agent-steps with
    a violated signal per env step) and ``eval/failures`` (episodes ended by a hard failure). With ``cost_units``
    also ``eval/episode_cost_<unit>/agent_i`` (:class:`~safe_marl.training.episodes.CostUnits`: the mean over
    ended episodes of the violated signals, of the agent-steps with one, and of the failures) and
    ``eval/episodes``. When no episode ends within ``steps`` the episode metrics are missing and a warning says why.
    """
    env = path.env
    B, N = env.num_envs, env.n_agents
    if seed is not None:
        env.set_seed(seed)
    path.reset()
    tracker = EpisodeTracker(B, N, env.device, track_extra=True)
    units = CostUnits(B, N, env.device) if cost_units else None
    returns, lengths, abs_means, costs, terminations, unit_sums = [], [], [], [], [], []
    norm = torch.zeros(N)
    T = -(-steps // B)
    for _ in range(T):
        step = path.step(random=False, explore=explore)
        r, length, abs_mean = tracker.step(step.reward.squeeze(-1), step.done.squeeze(-1),
                                           step.action.abs().mean(-1), any_done=step.ended)
        if units is not None:
            unit_sums.append(units.step(step))
        if length.numel():
            returns.append(r), lengths.append(length), abs_means.append(abs_mean)
        norm += step.action.norm(dim=-1).sum(0)  # a float sum: added step by step, so its rounding stays as it was
        costs.append(step.cost), terminations.append(step.terminated)  # counted once at the end (exact integers)
    out: dict[str, float] = {}
    if lengths:
        returns, lengths, abs_means = torch.cat(returns), torch.cat(lengths), torch.cat(abs_means)
        out.update({f"{prefix}/episode_reward/agent_{i}": returns[:, i].mean().item() for i in range(N)})
        out[f"{prefix}/episode_length"] = lengths.float().mean().item()
        out.update({f"{prefix}/action_abs_mean/agent_{i}": abs_means[:, i].mean().item() for i in range(N)})
        if units is not None:
            out.update(CostUnits.metrics(torch.cat(unit_sums), prefix))
            out[f"{prefix}/episodes"] = float(lengths.numel())
    else:
        warnings.warn(
            f"train.eval_steps={steps} gives {T} steps in each of {B} eval envs and no evaluation episode ended "
            f"(episodes last up to {getattr(env, 'max_steps', '?')} steps), so eval/episode_reward, "
            f"eval/episode_length and eval/action_abs_mean are not logged; raise train.eval_steps",
            stacklevel=2,
        )
    out.update({f"{prefix}/action_magnitude/agent_{i}": (norm[i] / (T * B)).item() for i in range(N)})
    out[f"{prefix}/violations"] = int((torch.cat(costs) > 0).sum()) / (T * B)
    out[f"{prefix}/failures"] = float(torch.cat(terminations).sum())
    return out

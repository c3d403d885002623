"""Running per-env episode statistics, fed one env step of the batch at a time."""

from __future__ import annotations

import torch
from torch import Tensor


class EpisodeTracker:
    """Accumulates returns and lengths (and optionally a per-step quantity) of the episodes running in ``B`` envs.

    Args:
        num_envs: ``B``; n_agents: ``N``; device: where the running sums live.
        track_extra: also sum a per-agent quantity per episode (e.g. ``mean_d |a_d|``) and return its
            per-episode mean (or its sum, with ``extra_mean=False``: an episode's cost).
    """

    def __init__(self, num_envs: int, n_agents: int, device: torch.device | str = "cpu", track_extra: bool = False,
                 extra_mean: bool = True):
        self.extra_mean = extra_mean
        self.returns = torch.zeros(num_envs, n_agents, device=device)
        self.lengths = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.extra = torch.zeros(num_envs, n_agents, device=device) if track_extra else None
        self._none = (self.returns[:0].clone(), self.lengths[:0].clone(), self.returns[:0].clone())
        # a Python 1 is a new tensor on every call; a 0-dim CPU one is a scalar operand on any device (also
        # after load_state_dict brings the running sums from another device)
        self._one = torch.ones((), dtype=torch.long)

    def step(self, reward: Tensor, done: Tensor, extra: Tensor | None = None, any_done: bool | None = None
             ) -> tuple[Tensor, Tensor, Tensor]:
        """Add one step: ``reward`` ``(B, N)``, ``done`` ``(B,)`` bool, ``extra`` ``(B, N)`` (with ``track_extra``).

        ``any_done``: ``done.any()`` when the caller knows it already (the step path does), which saves its sync.

        Returns:
            the episodes that ended at this step: returns ``(E, N)``, lengths ``(E,)`` and the per-episode mean
            (or sum) of ``extra`` ``(E, N)`` (empty without ``track_extra``).
        """
        self.returns += reward
        self.lengths += self._one
        if self.extra is not None:
            self.extra += extra
        if not (done.any() if any_done is None else any_done):
            return self._none
        returns, lengths = self.returns[done], self.lengths[done]
        means = self._none[2]
        if self.extra is not None:
            means = self.extra[done] / lengths.unsqueeze(-1) if self.extra_mean else self.extra[done]
        self.returns[done] = 0.0
        self.lengths[done] = 0
        if self.extra is not None:
            self.extra[done] = 0.0
        return returns, lengths, means

    def state_dict(self) -> dict[str, Tensor]:
        state = {"returns": self.returns.clone(), "lengths": self.lengths.clone()}
        if self.extra is not None:
            state["extra"] = self.extra.clone()
        return state

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.returns, self.lengths = state["returns"].clone(), state["lengths"].clone()
        if self.extra is not None:  # a checkpoint from before the extra was tracked: its episodes start at 0
            self.extra = state["extra"].clone() if "extra" in state else torch.zeros_like(self.returns)


UNITS = ("count", "indicator", "failure")


class CostUnits:
    """Every episode's cost in the units of safe RL, whatever a learner's own cost: ``count``, the violated
    signals summed over the episode (the env's ``("agents", "cost")``); ``indicator``, the agent-steps with
    any violated signal (Safety-Gymnasium's 0/1 per step); and ``failure``, 1 where the episode ended in a hard
    failure (the agent's ``terminated``), so that any charge per failure can be added afterwards.

    Args:
        num_envs: ``B``; n_agents: ``N``; device: where the running sums live.
    """

    def __init__(self, num_envs: int, n_agents: int, device: torch.device | str = "cpu"):
        self.n_agents = n_agents
        # its "returns" are the per-episode sums of each unit, per agent
        self.tracker = EpisodeTracker(num_envs, len(UNITS) * n_agents, device)

    def step(self, step) -> Tensor:
        """Add one :class:`~safe_marl.stepping.Step` (its ``cost`` and ``agent_terminated`` ``(B, N, 1)``, ``done``
        ``(B, 1)``).

        Returns:
            The episodes that ended: ``(E, N, 3)``, the sums of :data:`UNITS` in that order.
        """
        cost = step.cost.squeeze(-1)
        per_step = torch.stack((cost, (cost > 0).to(cost.dtype), step.agent_terminated.squeeze(-1).to(cost.dtype)),
                               -1).flatten(1)  # (B, 3 N): agent-major triples
        sums, _, _ = self.tracker.step(per_step, step.done.squeeze(-1), any_done=step.ended)
        return sums.view(-1, self.n_agents, len(UNITS))

    @staticmethod
    def metrics(sums: Tensor, prefix: str) -> dict[str, float]:
        """``<prefix>/episode_cost_<unit>/agent_i`` for each of :data:`UNITS`: the mean over the episodes
        ``sums`` ``(E, N, 3)``, ``E >= 1`` (for ``failure``: the share of episodes that ended in one)."""
        means = sums.mean(0)
        return {f"{prefix}/episode_cost_{unit}/agent_{i}": means[i, u].item()
                for u, unit in enumerate(UNITS) for i in range(means.shape[0])}

    def state_dict(self) -> dict[str, Tensor]:
        return self.tracker.state_dict()

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.tracker.load_state_dict(state)

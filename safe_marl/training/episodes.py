"""Running per-env episode statistics from collected batches."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor


class EpisodeTracker:
    """Accumulates returns and lengths of the episodes running in ``B`` envs across collector batches.

    Args:
        num_envs: ``B``; n_agents: ``N``; device: where the running sums live.
    """

    def __init__(self, num_envs: int, n_agents: int, device: torch.device | str = "cpu"):
        self.returns = torch.zeros(num_envs, n_agents, device=device)
        self.lengths = torch.zeros(num_envs, dtype=torch.long, device=device)

    def update(self, batch: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Feed a batch ``(B, T)``; return the finished episodes' returns ``(E, N)`` and lengths ``(E,)``."""
        reward = batch["next", "agents", "reward"].squeeze(-1)  # (B, T, N)
        done = batch["next", "done"].squeeze(-1)  # (B, T)
        finished_returns, finished_lengths = [], []
        for t in range(done.shape[1]):  # T steps per batch (usually 1): the envs are vectorised
            self.returns += reward[:, t]
            self.lengths += 1
            ended = done[:, t]
            if ended.any():
                finished_returns.append(self.returns[ended])
                finished_lengths.append(self.lengths[ended])
                self.returns[ended] = 0.0
                self.lengths[ended] = 0
        if not finished_returns:
            return self.returns.new_zeros(0, self.returns.shape[1]), self.lengths.new_zeros(0)
        return torch.cat(finished_returns), torch.cat(finished_lengths)

    def state_dict(self) -> dict[str, Tensor]:
        return {"returns": self.returns.clone(), "lengths": self.lengths.clone()}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.returns, self.lengths = state["returns"].clone(), state["lengths"].clone()

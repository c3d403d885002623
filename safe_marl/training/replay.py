"""A replay buffer of plain preallocated tensors: one ring of ``capacity`` transitions of the whole agent group."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from safe_marl.validation import require_int

REPLAY = ("shared", "per_agent")
FIELDS = ("observation", "action", "reward", "next_observation", "terminated", "done")


class ReplayBuffer:
    """Transitions ``(o, a, r, o', terminated, done)`` of ``N`` agents in a ring of ``capacity`` slots.

    The float fields lie side by side in one tensor ``(capacity, N, 2 D + act_dim + 1)`` and the two flags in one
    bool tensor ``(capacity, N, 2)``, allocated up front (the pages are touched only as they fill); ``data`` holds
    each field as a view of them. A write is one concatenation into each storage and a sample one gather per
    storage: a sampled transition is one run of memory instead of six (a 256-row sample takes 46-60 us here, six
    gathers 85-165 us; a one-env write 20 us, six copies 34 us).

    ``replay="shared"`` draws one index per batch row for all agents (``torch.randint(len, (batch,))`` on torch's
    global RNG, the draw of TorchRL's ``RandomSampler``); ``"per_agent"`` draws independent indices per agent
    (``(batch, N)``), as if each agent had its own buffer of the same transitions (DESIGN §6 row 14).

    Args:
        capacity: slots; the oldest transitions are overwritten once full.
        n_agents: ``N``; obs_dim: ``D``; act_dim: action size.
        replay: ``"shared"`` or ``"per_agent"``.
        device: where the tensors live.

    Shapes: ``observation``/``next_observation`` ``(*, N, D)``, ``action`` ``(*, N, act_dim)``, ``reward``
    ``(*, N, 1)`` float, ``terminated``/``done`` ``(*, N, 1)`` bool.
    """

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, act_dim: int = 2, replay: str = "shared",
                 device: torch.device | str = "cpu"):
        require_int("algo.buffer_size", capacity)
        if replay not in REPLAY:
            raise ValueError(f"unknown algo.replay {replay!r}; allowed: {', '.join(map(repr, REPLAY))}")
        self.capacity, self.n_agents, self.replay = capacity, n_agents, replay
        self._widths = [obs_dim, act_dim, 1, obs_dim]  # the float fields, in FIELDS order
        self._floats = torch.empty(capacity, n_agents, sum(self._widths), device=device)
        self._flags = torch.empty(capacity, n_agents, 2, dtype=torch.bool, device=device)
        self.data = dict(zip(FIELDS, self._split(self._floats, self._flags)))
        self.cursor, self.size = 0, 0
        self._agent = torch.arange(n_agents, device=device)

    def __len__(self) -> int:
        return self.size

    def extend(self, observation: Tensor, action: Tensor, reward: Tensor, next_observation: Tensor,
               terminated: Tensor, done: Tensor) -> None:
        """Append ``B`` transitions (each argument ``(B, N, ...)`` as in the class docstring)."""
        values = (observation, action, reward, next_observation, terminated, done)
        if observation.shape[0] > self.capacity:  # only the newest ``capacity`` would survive anyway
            skip = observation.shape[0] - self.capacity
            values = tuple(v[-self.capacity:] for v in values)
            self.cursor, self.size = (self.cursor + skip) % self.capacity, min(self.size + skip, self.capacity)
        b = values[0].shape[0]
        end = self.cursor + b
        if end <= self.capacity:  # the common case: each storage's rows are one block, concatenated into in place
            torch.cat(values[:4], dim=-1, out=self._floats[self.cursor:end])
            torch.cat(values[4:], dim=-1, out=self._flags[self.cursor:end])
        else:
            index = torch.arange(self.cursor, end, device=observation.device) % self.capacity
            self._floats[index], self._flags[index] = torch.cat(values[:4], dim=-1), torch.cat(values[4:], dim=-1)
        self.cursor = end % self.capacity
        self.size = min(self.size + b, self.capacity)

    def sample(self, batch_size: int) -> dict[str, Tensor]:
        """A uniform batch (with replacement) of every field, ``(batch_size, N, ...)``."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        if self.replay == "shared":
            index = torch.randint(0, self.size, (batch_size,), device=self._agent.device)
            floats, flags = self._floats.index_select(0, index), self._flags.index_select(0, index)
        else:
            index = torch.randint(0, self.size, (batch_size, self.n_agents), device=self._agent.device)
            floats, flags = self._floats[index, self._agent], self._flags[index, self._agent]
        return dict(zip(FIELDS, self._split(floats, flags)))

    def _split(self, floats: Tensor, flags: Tensor) -> tuple[Tensor, ...]:
        """The six fields as views of the two storages (or of rows gathered from them), in FIELDS order."""
        # split_with_sizes: the views of split() without its Python wrapper (~5 us less per call)
        return (*floats.split_with_sizes(self._widths, dim=-1), *flags.split_with_sizes([1, 1], dim=-1))

    # --------------------------------------------------------------------------------------------- checkpoints
    def content(self) -> TensorDict | None:
        """The filled slots in slot order as a TensorDict ``(size, N)`` (views, no copy), ``None`` if empty."""
        if self.size == 0:
            return None
        return TensorDict({k: v[: self.size] for k, v in self.data.items()}, batch_size=[self.size, self.n_agents])

    def restore(self, content: TensorDict | None, cursor: int) -> None:
        """Refill from :meth:`content` and put the write position back at ``cursor`` (exact after a wrap too)."""
        self.size = 0 if content is None else content.batch_size[0]
        if self.size > self.capacity:
            raise ValueError(f"replay content of {self.size} transitions exceeds algo.buffer_size={self.capacity}")
        for k in FIELDS:
            if content is not None:
                self.data[k][: self.size] = content[k]
        # Without content the buffer starts empty: writing from slot 0 keeps [0, size) the filled slots (a
        # recorded cursor would leave them unwritten, and samples would read uninitialised memory).
        self.cursor = int(cursor) if content is not None else 0

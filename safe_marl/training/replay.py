"""A replay buffer of plain preallocated tensors: one ring of ``capacity`` transitions of the whole agent group."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from safe_marl.validation import require_int

REPLAY = ("shared", "per_agent")
FIELDS = ("observation", "action", "reward", "next_observation", "terminated", "done")
FLOAT_FIELDS, FLAG_FIELDS = FIELDS[:4], FIELDS[4:]
_MAX_PENDING = 1024  # steps held before they are written anyway (references only: a bound on what they keep alive)


class ReplayBuffer:
    """Transitions ``(o, a, r, o', terminated, done)`` of ``N`` agents in a ring of ``capacity`` slots.

    The float fields lie side by side in one tensor ``(capacity, N, 2 D + act_dim + 1)`` and the two flags in one
    bool tensor ``(capacity, N, 2)``, allocated up front (the pages are touched only as they fill); ``data`` holds
    each field as a view of them. A write is one concatenation into each storage and a sample one gather per
    storage: a sampled transition is one run of memory instead of six (``python scripts/bench_micro.py`` times
    one gather against six, and one write against six copies).

    ``extend(..., defer=True)`` keeps references to its tensors (and moves the cursor and size at once), and the
    next read (:meth:`sample`, :attr:`data`, :meth:`content`) writes every pending step with one concatenation
    per field. Between two updates the thesis schedule stores a whole episode, so one env's 200 writes become one
    (the copies are exact: the stored bits are the same). A deferring caller must not write into a tensor it
    handed over before the next read: the lean step path's outputs are fresh tensors, a collector's batches may
    be reused buffers.

    ``replay="shared"`` draws one index per batch row for all agents (``torch.randint(len, (batch,))`` on torch's
    global RNG, the draw of TorchRL's ``RandomSampler``); ``"per_agent"`` draws independent indices per agent
    (``(batch, N)``), as if each agent had its own buffer of the same transitions (DESIGN §6 row 14).

    Args:
        capacity: slots; the oldest transitions are overwritten once full.
        n_agents: ``N``; obs_dim: ``D``; act_dim: action size.
        replay: ``"shared"`` or ``"per_agent"``.
        device: where the tensors live.
        cost: also store a per-agent ``cost`` ``(*, N, 1)`` float (the Lagrangian learners'), after the
            float fields of ``FIELDS``.

    Shapes: ``observation``/``next_observation`` ``(*, N, D)``, ``action`` ``(*, N, act_dim)``, ``reward``
    ``(*, N, 1)`` float, ``terminated``/``done`` ``(*, N, 1)`` bool.
    """

    def __init__(self, capacity: int, n_agents: int, obs_dim: int, act_dim: int = 2, replay: str = "shared",
                 device: torch.device | str = "cpu", cost: bool = False):
        require_int("algo.buffer_size", capacity)
        if replay not in REPLAY:
            raise ValueError(f"unknown algo.replay {replay!r}; allowed: {', '.join(map(repr, REPLAY))}")
        self.capacity, self.n_agents, self.replay = capacity, n_agents, replay
        float_fields = FLOAT_FIELDS + (("cost",) if cost else ())
        self.fields = float_fields + FLAG_FIELDS  # the order of extend's arguments and of the storages
        self._floats_in = len(float_fields)
        self._widths = [obs_dim, act_dim, 1, obs_dim] + ([1] if cost else [])  # the float fields, in order
        self._floats = torch.empty(capacity, n_agents, sum(self._widths), device=device)
        self._flags = torch.empty(capacity, n_agents, 2, dtype=torch.bool, device=device)
        self._data = dict(zip(self.fields, self._split(self._floats, self._flags)))
        self.cursor, self.size = 0, 0
        self._agent = torch.arange(n_agents, device=device)
        self._pending: list[tuple[int, tuple[Tensor, ...]]] = []  # (first slot, the six fields) of unwritten steps

    def __len__(self) -> int:
        return self.size

    @property
    def data(self) -> dict[str, Tensor]:
        """Every field over all ``capacity`` slots, ``(capacity, N, ...)`` views of the storages.

        Pending writes are done first."""
        self._write_pending()
        return self._data

    def extend(self, observation: Tensor, action: Tensor, reward: Tensor, next_observation: Tensor,
               terminated: Tensor, done: Tensor, defer: bool = False, cost: Tensor | None = None) -> None:
        """Append ``B`` transitions (each argument ``(B, N, ...)`` as in the class docstring).

        ``defer``: write them with the next read instead of now (see the class docstring).
        ``cost``: required when the buffer stores it, refused else.
        """
        if (cost is not None) != ("cost" in self.fields):
            raise ValueError("this replay buffer " + ("stores a cost: pass cost=" if cost is None else
                                                      "stores no cost (build it with cost=True)"))
        values = (observation, action, reward, next_observation) + ((cost,) if cost is not None else ()) + (
            terminated, done)
        if observation.shape[0] > self.capacity:  # only the newest ``capacity`` would survive anyway
            skip = observation.shape[0] - self.capacity
            values = tuple(v[-self.capacity:] for v in values)
            self.cursor, self.size = (self.cursor + skip) % self.capacity, min(self.size + skip, self.capacity)
        b = values[0].shape[0]
        self._pending.append((self.cursor, values))
        if not defer or len(self._pending) >= _MAX_PENDING:
            self._write_pending()
        self.cursor = (self.cursor + b) % self.capacity
        self.size = min(self.size + b, self.capacity)

    def _write_pending(self) -> None:
        """Write the pending steps: one block of slots by one concatenation per field, else step by step."""
        pending = self._pending
        if not pending:
            return
        self._pending = []
        start = pending[0][0]
        rows = sum(values[0].shape[0] for _, values in pending)
        if len(pending) > 1 and start + rows <= self.capacity:  # consecutive slots (no wrap): one block
            pending = [(start, tuple(torch.cat([values[i] for _, values in pending])
                                     for i in range(len(self.fields))))]
        f = self._floats_in
        for first, values in pending:  # in order, so a slot written twice keeps the newer step
            end = first + values[0].shape[0]
            if end <= self.capacity:  # each storage's rows are one block, concatenated into in place
                torch.cat(values[:f], dim=-1, out=self._floats[first:end])
                torch.cat(values[f:], dim=-1, out=self._flags[first:end])
            else:
                index = torch.arange(first, end, device=self._agent.device) % self.capacity
                self._floats[index], self._flags[index] = torch.cat(values[:f], dim=-1), torch.cat(values[f:], dim=-1)

    def sample(self, batch_size: int) -> dict[str, Tensor]:
        """A uniform batch (with replacement) of every field, ``(batch_size, N, ...)``."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        self._write_pending()
        if self.replay == "shared":
            index = torch.randint(0, self.size, (batch_size,), device=self._agent.device)
            floats, flags = self._floats.index_select(0, index), self._flags.index_select(0, index)
        else:
            index = torch.randint(0, self.size, (batch_size, self.n_agents), device=self._agent.device)
            floats, flags = self._floats[index, self._agent], self._flags[index, self._agent]
        return dict(zip(self.fields, self._split(floats, flags)))

    def _split(self, floats: Tensor, flags: Tensor) -> tuple[Tensor, ...]:
        """The fields as views of the two storages (or of rows gathered from them), in ``fields`` order."""
        # split_with_sizes: the views of split() without its Python wrapper (scripts/bench_micro.py)
        return (*floats.split_with_sizes(self._widths, dim=-1), *flags.split_with_sizes([1, 1], dim=-1))

    # --------------------------------------------------------------------------------------------- checkpoints
    def content(self) -> TensorDict | None:
        """The filled slots in slot order as a TensorDict ``(size, N)`` (views, no copy), ``None`` if empty."""
        if self.size == 0:
            return None
        return TensorDict({k: v[: self.size] for k, v in self.data.items()}, batch_size=[self.size, self.n_agents])

    def restore(self, content: TensorDict | None, cursor: int) -> None:
        """Refill from :meth:`content` and put the write position back at ``cursor`` (exact after a wrap too)."""
        self._pending = []  # overwritten by the content anyway
        self.size = 0 if content is None else content.batch_size[0]
        if self.size > self.capacity:
            raise ValueError(f"replay content of {self.size} transitions exceeds algo.buffer_size={self.capacity}")
        if content is not None and set(content.keys()) != set(self.fields):
            raise ValueError(f"replay content holds {sorted(content.keys())}; this run's buffer stores "
                             f"{sorted(self.fields)} (algo.lagrangian differs?)")
        for k in self.fields:
            if content is not None:
                self._data[k][: self.size] = content[k]
        # Without content the buffer starts empty: writing from slot 0 keeps [0, size) the filled slots (a
        # recorded cursor would leave them unwritten, and samples would read uninitialised memory).
        self.cursor = int(cursor) if content is not None else 0

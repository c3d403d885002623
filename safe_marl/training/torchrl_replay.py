"""TorchRL's replay buffer (``TensorDictReplayBuffer`` on a ``LazyTensorStorage``, uniform ``RandomSampler``)
behind the interface of :class:`~safe_marl.training.replay.ReplayBuffer`: the ``loss=torchrl`` learners' replay."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from safe_marl.algorithms.torchrl_learner import as_batch
from safe_marl.training.replay import FIELDS
from safe_marl.validation import require_int

AGENTS = "agents"
_KEYS = {"observation": (AGENTS, "observation"), "action": (AGENTS, "action"),
         "reward": ("next", AGENTS, "reward"), "next_observation": ("next", AGENTS, "observation"),
         "terminated": ("next", AGENTS, "terminated"), "done": ("next", AGENTS, "done")}


class TorchRLReplay:
    """Transitions of ``N`` agents in TorchRL's ring buffer of ``capacity`` slots, sampled uniformly with
    replacement: ``RandomSampler`` draws ``torch.randint(len, (batch,))`` on torch's global RNG, the draw of
    :class:`~safe_marl.training.replay.ReplayBuffer` with ``replay="shared"``, so both buffers sample the same
    transitions from the same content.

    A sample is a TensorDict ``(batch,)`` with the group's keys (``("agents", "observation")``,
    ``("next", "agents", "reward")`` ...), what TorchRL's losses read. Checkpoints hold the same flat fields
    as the fused replay's (:meth:`content`), restored by extending a fresh buffer and setting its writer's cursor.

    Args:
        capacity: slots (``algo.buffer_size``); n_agents: ``N``; device: where the storage lives.
    """

    fields = FIELDS

    def __init__(self, capacity: int, n_agents: int, device: torch.device | str = "cpu"):
        require_int("algo.buffer_size", capacity)
        self.capacity, self.n_agents, self.device = capacity, n_agents, torch.device(device)
        self.buffer = self._empty_buffer()

    def _empty_buffer(self) -> TensorDictReplayBuffer:
        return TensorDictReplayBuffer(storage=LazyTensorStorage(self.capacity, device=self.device),
                                      sampler=RandomSampler())

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def cursor(self) -> int:
        """The next slot the writer fills."""
        return int(self.buffer.writer.state_dict()["_cursor"])

    def extend(self, observation: Tensor, action: Tensor, reward: Tensor, next_observation: Tensor,
               terminated: Tensor, done: Tensor, defer: bool = False, cost: Tensor | None = None) -> None:
        """Append ``B`` transitions (each ``(B, N, ...)``, as :meth:`ReplayBuffer.extend`; ``defer`` is ignored:
        the storage copies at once)."""
        if cost is not None:
            raise ValueError("TorchRL's replay here stores no cost (the Lagrangian learners are loss=fused's)")
        self.buffer.extend(as_batch(observation, action, reward, next_observation, terminated, done))

    def sample(self, batch_size: int) -> TensorDict:
        """A uniform batch (with replacement), a TensorDict ``(batch_size,)``."""
        if len(self.buffer) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        return self.buffer.sample(batch_size)

    # --------------------------------------------------------------------------------------------- checkpoints
    def content(self) -> TensorDict | None:
        """The filled slots in slot order as flat fields ``(size, N)``, as :meth:`ReplayBuffer.content`."""
        size = len(self.buffer)
        if size == 0:
            return None
        stored = self.buffer.storage[:size]
        return TensorDict({name: stored.get(key) for name, key in _KEYS.items()}, batch_size=[size, self.n_agents])

    def restore(self, content: TensorDict | None, cursor: int) -> None:
        """Refill from :meth:`content` and put the writer back at ``cursor``."""
        self.buffer = self._empty_buffer()
        if content is None:
            return
        if set(content.keys()) != set(FIELDS):
            raise ValueError(f"replay content holds {sorted(content.keys())}; this run's buffer stores "
                             f"{sorted(FIELDS)} (algo.lagrangian differs?)")
        size = content.batch_size[0]
        if size > self.capacity:
            raise ValueError(f"replay content of {size} transitions exceeds algo.buffer_size={self.capacity}")
        self.extend(*(content[name] for name in FIELDS))
        state = self.buffer.writer.state_dict()
        state["_cursor"] = int(cursor)
        self.buffer.writer.load_state_dict(state)

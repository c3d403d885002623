"""The learner's side of the step path (its policy and its update from a replay sample), and the same
:class:`~safe_marl.stepping.Step` stream from a TorchRL collector (``collector=multisync``).

The lean step path itself (:class:`~safe_marl.stepping.StepPath`) lives in :mod:`safe_marl.stepping`, below both
this package and :mod:`safe_marl.safety` (whose pre-training steps the env on it too); it is re-exported here.
"""

from __future__ import annotations

from collections.abc import Callable

from tensordict import TensorDict
from torch import Tensor
from torchrl.collectors import Collector

from safe_marl.compat import collector_carrier, load_collector_carrier
from safe_marl.stepping import AGENTS, Step, StepPath, first_episode_cuts, per_agent

__all__ = ["CollectorSteps", "Step", "StepPath", "actor_of", "first_episode_cuts", "updater_of"]


def actor_of(agents) -> Callable[[Tensor], Tensor]:
    """The deterministic policy ``(B, N, D) -> (B, N, 2)`` of a learner (:meth:`DDPGAgents.act`)."""
    return agents.act


def updater_of(agents) -> Callable[[object], tuple[Tensor, ...]]:
    """One learner update from a sample of its replay (the fused learner's :meth:`ReplayBuffer.sample` dict, the
    TorchRL one's TensorDict), returning the per-agent values of the learner's ``loss_names``."""
    return agents.learn


class CollectorSteps:
    """The same :class:`Step` stream from a TorchRL collector (``collector=multisync``: env copies in workers).

    The collector runs TorchRL's own path (``agents.policy(safety)``, ``step_and_maybe_reset``); there is no
    staggered start. A single-process ``Collector`` checkpoints exactly (:meth:`carrier`); a multi-process one
    does not (its in-flight steps live in the workers).
    """

    def __init__(self, collector, start_flag: Tensor, n_agents: int):
        self.collector, self.start_flag, self.n_agents = collector, start_flag, n_agents
        self._iterator = iter(collector)
        self.last_batch = None
        self.exact = isinstance(collector, Collector)  # whether carrier() holds everything the next step needs

    def carrier(self) -> TensorDict:
        """What the collector's next step starts from (its carried step), for exact checkpoints."""
        return collector_carrier(self.collector)

    def load_carrier(self, carrier: TensorDict) -> None:
        load_collector_carrier(self.collector, carrier)

    def step(self, random: bool = False, explore: bool = True) -> Step:
        self.start_flag.fill_(random)
        batch = next(self._iterator)
        batch = batch.reshape(-1)  # workers stack: (W, B, 1) -> (W B)
        self.last_batch = batch
        nxt = batch.get("next")
        infeasible = batch.get((AGENTS, "safety", "infeasible"), None)
        proposal = batch.get((AGENTS, "action_proposed"), None)
        action = batch.get((AGENTS, "action"))
        reward, terminated, done = nxt.get((AGENTS, "reward")), nxt.get("terminated"), nxt.get("done")
        agent_terminated, agent_done = nxt.get((AGENTS, "terminated"), None), nxt.get((AGENTS, "done"), None)
        if agent_done is None:  # an env with root flags only (VMAS): every agent takes its env's, as StepPath does
            agent_terminated, agent_done = per_agent(terminated, reward.shape[-2]), per_agent(done, reward.shape[-2])
        return Step(batch.get((AGENTS, "observation")), batch.get((AGENTS, "state")),
                    batch.get((AGENTS, "constraint")), action if proposal is None else proposal, action,
                    reward, nxt.get((AGENTS, "cost")), nxt.get((AGENTS, "observation")),
                    terminated, done, agent_terminated, agent_done,
                    None if infeasible is None else infeasible.squeeze(-1), nxt.get((AGENTS, "constraint")))

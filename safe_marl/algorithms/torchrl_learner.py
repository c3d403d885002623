"""The learners on TorchRL's own training objects (``loss=torchrl``): ``DDPGLoss`` or ``TD3Loss`` for the agent
group, ``SoftUpdate`` for the targets and torch's Adam, beside the fused update of :mod:`~safe_marl.algorithms.ddpg`.

The group is one pair of stacked networks (:class:`~safe_marl.algorithms.nets.Actor`/``Critic``, one weight set
per agent) behind the nested ``("agents", ...)`` keys, as BenchMARL builds a group's loss. The losses come back
per agent-sample (``reduction="none"``, ``(M, N)``); each agent's is its batch mean, and the step descends their
sum, so every agent's gradient is that of its own loss (what the fused update computes).

What this path is for: plugging in another TorchRL loss (a subclass overrides :meth:`TorchRLAgents._make_loss`,
as :class:`TD3Agents` does). The fused update is for speed (``python scripts/bench_update.py``).

One semantic difference: with a centralised critic (``algo=maddpg``) ``DDPGLoss``'s actor loss puts *every*
agent's current action ``mu(o)`` into each critic, so actor ``j`` also follows ``dQ_i/da_j`` (BenchMARL's MADDPG);
the fused update holds the other agents' replayed actions ``a_{-i}`` (Lowe et al. 2017). The independent
learners (``algo=iddpg``) are the same maths on both paths (``tests/test_torchrl_stack.py``).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.objectives import DDPGLoss, SoftUpdate, TD3Loss, ValueEstimators

from safe_marl.algorithms.adam import load_own_state
from safe_marl.algorithms.modules import ACTION, AGENTS, GaussianNoise, KeyModule, UniformStart, exploration_policy
from safe_marl.contract import random_action_bounds
from safe_marl.algorithms.nets import Actor, Critic
from safe_marl.algorithms.settings import DDPGSettings, TD3Settings

OBSERVATION = (AGENTS, "observation")
VALUE = (AGENTS, "state_action_value")
LOSS_KEYS: Mapping[str, object] = MappingProxyType({"reward": (AGENTS, "reward"), "done": (AGENTS, "done"), "terminated": (AGENTS, "terminated"),
             "state_action_value": VALUE})


class TorchRLAgents:
    """Actors, critics, a TorchRL loss with its target parameters, ``SoftUpdate`` and two Adam optimisers.

    The same settings as :class:`~safe_marl.algorithms.DDPGAgents` (``update_order``, ``loss_function``, ``polyak``
    ...); the networks are drawn in the same order, so the same seed starts both learners from the same weights.

    Attributes:
        actor, critic: the group's networks, each in a :class:`~safe_marl.algorithms.modules.KeyModule`.
        loss: the TorchRL loss (``DDPGLoss``; ``TD3Loss`` for :class:`TD3Agents`), with the group's keys.
        target_updater: TorchRL's ``SoftUpdate`` of the loss's targets (``eps = polyak``).
        start: the :class:`~safe_marl.algorithms.modules.UniformStart` in front of the actor.
        noise: the Gaussian exploration noise, clipped to the action spec's bounds.
        updates: the updates run so far (TD3 steps its actor on every ``policy_delay``-th).

    Args:
        env: the env (for the specs).
        settings: hyperparameters (``lagrangian`` and ``replay=per_agent`` are the fused update's only).

    Raises:
        ValueError: settings that only the fused update has (:meth:`check`).
    """

    loss_names = ("actor_loss", "critic_loss")
    multiplier = None  # no Lagrangian learner on this path
    stack = "torchrl"  # replay: TorchRL's buffer (safe_marl.training.torchrl_replay)

    @staticmethod
    def check(settings: DDPGSettings) -> None:
        """Refuse the settings that only the fused update has, in one line.

        Args:
            settings: the learner's settings.

        Raises:
            ValueError: ``lagrangian=true``, or a ``replay`` other than ``"shared"``.
        """
        if settings.lagrangian:
            raise ValueError("loss=torchrl has no Lagrangian learner (algo.lagrangian=true): its cost critic lives in "
                             "the fused update; use loss=fused")
        if settings.replay != "shared":
            raise ValueError(f"loss=torchrl samples TorchRL's replay buffer of joint transitions: algo.replay="
                             f"{settings.replay!r} needs loss=fused; allowed here: 'shared'")

    def __init__(self, env: EnvBase, settings: DDPGSettings):
        self.check(settings)
        self.settings, self.n_agents, s = settings, env.n_agents, settings
        obs_dim = env.full_observation_spec_unbatched[OBSERVATION].shape[-1]
        spec = env.full_action_spec_unbatched[ACTION]
        act_dim = spec.shape[-1]
        actor = Actor(env.n_agents, obs_dim, act_dim, s.actor_hidden, init=s.init).to(env.device)
        critic = Critic(env.n_agents, obs_dim, act_dim, s.critic_obs_hidden, s.critic_act_hidden, s.critic_hidden,
                        centralised=s.centralised, init=s.init).to(env.device)
        self.actor = KeyModule(actor, [OBSERVATION], ACTION)
        self.critic = KeyModule(critic, [OBSERVATION, ACTION], VALUE)
        self.loss = self._make_loss(spec)
        self.loss.set_keys(**self._keys)
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=s.gamma)
        self.target_updater = SoftUpdate(self.loss, eps=s.polyak)
        self.actor_optimiser = torch.optim.Adam(list(self._params("actor")), lr=s.actor_lr)
        self.critic_optimiser = torch.optim.Adam(list(self._params(self._critic_name)), lr=s.critic_lr)
        self.start = UniformStart(self.actor, spec.shape[-1], *random_action_bounds(env))
        self.noise = GaussianNoise(s.noise_std, spec.space.low.to(env.device), spec.space.high.to(env.device))
        self.updates = 0

    _critic_name = "value"  # DDPGLoss's name for it (TD3Loss: "qvalue")
    _keys = LOSS_KEYS

    def _make_loss(self, spec) -> DDPGLoss:
        """The TorchRL loss of the group; a subclass returns another (its keys are set to the group's after)."""
        return DDPGLoss(self.actor, self.critic, loss_function=self.settings.loss_function, delay_actor=True,
                        delay_value=True, reduction="none")

    def _params(self, name: str):
        """The loss's parameters of one network (``actor``, ``value`` or ``qvalue``), as the optimiser steps them."""
        return getattr(self.loss, f"{name}_network_params").values(include_nested=True, leaves_only=True)

    # ------------------------------------------------------------------------------------------------ acting
    def policy(self, safety_layer: TensorDictModuleBase | None = None) -> TensorDictSequential:
        """``start/actor -> noise -> safety layer [-> direct start]``, as :meth:`DDPGAgents.policy`.

        Args:
            safety_layer: the safety layer to put after the noise, or ``None``.

        Returns:
            The collector's policy, a ``TensorDictSequential``
                (:func:`~safe_marl.algorithms.modules.exploration_policy`).
        """
        return exploration_policy(self.start, self.noise, safety_layer, self.settings.random_start)

    @torch.no_grad()
    def act(self, observation: Tensor) -> Tensor:
        """The deterministic actions ``mu_i(o_i)``, no gradient.

        Args:
            observation: every agent's observation ``(*B, N, obs_dim)``.

        Returns:
            The actor's actions ``(*B, N, act_dim)`` in ``[-1, 1]``: no noise, no start-step draw.
        """
        return self.actor.module(observation)

    # ------------------------------------------------------------------------------------------------ update
    def learn(self, batch: TensorDictBase) -> tuple[Tensor, ...]:
        """One update from a TorchRL replay sample: critic and actor steps in ``update_order``, then the targets.

        Args:
            batch: a TensorDict ``(M,)`` of the env's keys (``("agents", "observation")``, ``("agents", "action")``
                and ``"next"``'s reward, observation, done and terminated, each ``(M, N, ...)``).

        Returns:
            ``(actor_loss, critic_loss)``, ``(N,)`` each, each agent's batch mean. The actor's is NaN on an update
                that does not step it (TD3 between its delayed steps), and the targets then stay.
        """
        step_actor = self._actor_step()
        value = self._critic_loss(batch)
        if self.settings.update_order == "critic_first":  # the actor loss then reads the updated critic
            _descend([self.critic_optimiser], value)
            actor = self._actor_loss(batch) if step_actor else None
            if actor is not None:
                _descend([self.actor_optimiser], actor)
        else:  # both losses on the pre-update critic (DDPGLoss's forward); one backward, as no step is in between
            actor = self._actor_loss(batch) if step_actor else None
            _descend([self.critic_optimiser] + ([self.actor_optimiser] if actor is not None else []),
                     value if actor is None else value + actor)
        if actor is not None:
            self.target_updater.step()
        self.updates += 1
        return (actor.detach() if actor is not None else torch.full_like(value, float("nan")), value.detach())

    def _actor_step(self) -> bool:
        """Whether this update steps the actor (and the targets): every update for DDPG."""
        return True

    def _critic_loss(self, batch: TensorDictBase) -> Tensor:
        return self.loss.loss_value(batch)[0].mean(0)  # (M, N) -> (N,)

    def _actor_loss(self, batch: TensorDictBase) -> Tensor:
        return self.loss.loss_actor(batch)[0].mean(0)

    # ------------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        """The learner's state for a checkpoint: tensors and plain containers only (it loads with
        ``weights_only=True``).

        Returns:
            ``{"loss": ..., "actor_optimiser": ..., "critic_optimiser": ..., "updates": int}``.
        """
        return {"loss": self.loss.state_dict(), "actor_optimiser": self.actor_optimiser.state_dict(),
                "critic_optimiser": self.critic_optimiser.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        """Load a :meth:`state_dict` in place (the optimisers keep the live parameters).

        Args:
            state: what :meth:`state_dict` returned.

        Raises:
            ValueError: a state of the fused update (``loss=fused``).
        """
        if "loss" not in state:
            raise ValueError(f"this checkpoint's learner is the fused update's (keys {sorted(state)}); this run "
                             "trains with loss=torchrl")
        self.loss.load_state_dict(state["loss"])  # in place: the optimisers keep the live parameters
        load_own_state(self.actor_optimiser, state["actor_optimiser"])
        load_own_state(self.critic_optimiser, state["critic_optimiser"])
        self.updates = int(state["updates"])


class TD3Agents(TorchRLAgents):
    """TD3 (Fujimoto et al. 2018) on TorchRL's ``TD3Loss``: twin critics per agent (the minimum of their targets),
    target policy smoothing (``clip(N(0, policy_noise), ±noise_clip)`` on the target action) and the actor and
    targets stepped every ``policy_delay`` updates. The critic loss is the sum of the twins' losses.

    Everything else is :class:`TorchRLAgents`'s; :meth:`TorchRLAgents.learn` returns NaN for the actor's loss on
    the updates that do not step it.

    Args:
        env: the env (for the specs; the smoothed target action is clipped to its action spec's bounds).
        settings: :class:`~safe_marl.algorithms.TD3Settings` (``policy_delay``, ``policy_noise``, ``noise_clip``).

    Raises:
        TypeError: ``settings`` is not a ``TD3Settings``.
        ValueError: settings that only the fused update has (:meth:`TorchRLAgents.check`).
    """

    _critic_name = "qvalue"
    _keys = MappingProxyType({**LOSS_KEYS, "action": ACTION})  # the replayed action, which the target smoothing noise is shaped like

    def __init__(self, env: EnvBase, settings: TD3Settings):
        if not isinstance(settings, TD3Settings):
            raise TypeError(f"TD3Agents needs TD3Settings, got {type(settings).__name__}")
        super().__init__(env, settings)

    def _make_loss(self, spec) -> TD3Loss:
        s = self.settings
        return TD3Loss(self.actor, self.critic, bounds=(spec.space.low, spec.space.high), num_qvalue_nets=2,
                       policy_noise=s.policy_noise, noise_clip=s.noise_clip, loss_function=s.loss_function,
                       delay_actor=True, delay_qvalue=True, reduction="none")

    def _actor_step(self) -> bool:
        return self.updates % self.settings.policy_delay == 0

    def _critic_loss(self, batch: TensorDictBase) -> Tensor:
        return self.loss.value_loss(batch)[0].mean(0)

    def _actor_loss(self, batch: TensorDictBase) -> Tensor:
        return self.loss.actor_loss(batch)[0].mean(0)


def _descend(optimisers: list[torch.optim.Optimizer], losses: Tensor) -> None:
    """One step of each optimiser on the sum of the agents' losses ``(N,)`` (each loss reaches its own network:
    the actor loss reads a detached critic)."""
    for optimiser in optimisers:
        optimiser.zero_grad(set_to_none=True)
    losses.sum().backward()
    for optimiser in optimisers:
        optimiser.step()


def as_batch(observation: Tensor, action: Tensor, reward: Tensor, next_observation: Tensor, terminated: Tensor,
             done: Tensor | None = None) -> TensorDict:
    """Transitions as the TorchRL losses read them: ``(M,)`` with the group's keys (each field ``(M, N, ...)``)."""
    m, n = observation.shape[:2]
    done = terminated if done is None else done
    return TensorDict({AGENTS: TensorDict({"observation": observation, "action": action}, batch_size=[m, n]),
                       "next": TensorDict({AGENTS: TensorDict({"observation": next_observation, "reward": reward,
                                                               "terminated": terminated, "done": done},
                                                              batch_size=[m, n])}, batch_size=[m])},
                      batch_size=[m])

"""Independent DDPG and MADDPG for an agent group: one fused update for every agent, and the collector's policy."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor
from torchrl.envs import EnvBase

from safe_marl.algorithms import backprop
from safe_marl.algorithms.adam import adam_step, load_own_state
from safe_marl.algorithms.lagrangian import PIDMultiplier
from safe_marl.algorithms.modules import ACTION, AGENTS, GaussianNoise, KeyModule, UniformStart, exploration_policy
from safe_marl.contract import random_action_bounds
from safe_marl.algorithms.nets import Actor, Critic, actor_forward, from_agent_major, to_agent_major
from safe_marl.algorithms.settings import DDPGSettings
from safe_marl.algorithms.update import DISTANCES, critic_inputs, own_action_inputs, polyak_update, td_target

OBSERVATION = (AGENTS, "observation")


class DDPGAgents:
    """Actors, critics, their targets and the optimisers of every agent of the group, updated in one pass.

    Every network holds one weight set per agent stacked on a leading agent dimension
    (:mod:`~safe_marl.algorithms.nets`); one update runs the losses of :mod:`~safe_marl.algorithms.update` for
    all agents with a few batched matmuls and their hand-written backward (:mod:`~safe_marl.algorithms.backprop`;
    no critic weight gradients in the actor step), one fused Adam step per network
    (:func:`~safe_marl.algorithms.adam.adam_step`) and one polyak step.

    ``update_order``: ``critic_first`` steps the critic, then takes the actor loss on the updated critic;
    ``simultaneous`` takes both on the pre-update critic, as TorchRL's ``DDPGLoss``.

    ``lagrangian``: the critic holds two heads per agent (reward and cost, one stacked network: the same
    matmuls), the update also reads the per-agent cost, and the actor maximises ``Q_i - lambda_i Q^c_i``
    (divided by ``1 + lambda_i`` under ``lambda_normalise``) with ``lambda`` from :attr:`multiplier` (stepped by
    :meth:`observe_costs` on finished episodes).

    Attributes:
        actor: the actor as a :class:`~safe_marl.algorithms.modules.KeyModule`
            (``("agents", "observation") -> ("agents", "action")``).
        critic: the critic as a ``KeyModule`` (``-> ("agents", "state_action_value")``).
        actor_target, critic_target: the target networks (no gradients; the polyak step moves them).
        start: the :class:`~safe_marl.algorithms.modules.UniformStart` in front of the actor.
        noise: the Gaussian exploration noise, clipped to the action spec's bounds.
        multiplier: the :class:`~safe_marl.algorithms.lagrangian.PIDMultiplier` of the Lagrangian learner, else
            ``None``.
        loss_names: the names of :meth:`update_tensors`' values, in order.

    Args:
        env: the env (for the specs: ``("agents", "observation")`` and ``("agents", "action")``).
        settings: hyperparameters.
    """

    stack = "fused"  # replay: safe_marl.training.replay.ReplayBuffer

    def __init__(self, env: EnvBase, settings: DDPGSettings):
        self.settings, self.n_agents = settings, env.n_agents
        obs_dim = env.full_observation_spec_unbatched[OBSERVATION].shape[-1]
        act_dim = env.full_action_spec_unbatched[ACTION].shape[-1]
        s = settings
        self.heads = 2 if s.lagrangian else 1
        actor = Actor(env.n_agents, obs_dim, act_dim, s.actor_hidden, init=s.init).to(env.device)
        critic = Critic(env.n_agents, obs_dim, act_dim, s.critic_obs_hidden, s.critic_act_hidden, s.critic_hidden,
                        centralised=s.centralised, init=s.init, heads=self.heads).to(env.device)
        # (actor, critic) for plain DDPG; the Lagrangian learner adds its cost critic's loss and mean Q^c
        self.loss_names = ("actor_loss", "critic_loss") + (("cost_critic_loss", "cost_value") if s.lagrangian else ())
        self.multiplier = (PIDMultiplier(env.n_agents, s.cost_limit, s.lambda_lr, s.lambda_init, s.lambda_kp,
                                         s.lambda_kd, s.lambda_every, s.lambda_window, s.lambda_warmup,
                                         device=env.device) if s.lagrangian else None)
        n = env.n_agents  # the reward critics' discount, then the cost critics'
        self._gamma = (s.gamma if not s.lagrangian else
                       torch.tensor([s.gamma] * n + [s.cost_gamma] * n, device=env.device).view(2 * n, 1, 1))
        self.actor = KeyModule(actor, [OBSERVATION], ACTION)
        self.critic = KeyModule(critic, [OBSERVATION, ACTION], (AGENTS, "state_action_value"))
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        # Each network's parameters (and gradients) are views of one flat buffer: Adam and the polyak step run
        # one kernel per network instead of one per tensor.
        self._online = [actor.share_buffer_(), critic.share_buffer_()]
        self._targets = [self.actor_target.share_buffer_(), self.critic_target.share_buffer_()]
        self._actor_params, self._critic_params = actor.flat_params(), critic.flat_params()
        # the targets' tensors and the critic's constants, read once: walking the modules on every update costs
        self._target_params = (self.actor_target.flat_params(), self.critic_target.flat_params())
        self._block_mask, self._obs_in = critic.block_mask, critic.obs_in
        self._grads = [torch.zeros_like(flat) for flat in self._online]
        self._actor_grads = _views(self._grads[0], self._actor_params)
        self._critic_grads = _views(self._grads[1], self._critic_params)
        for p, g in zip(self._actor_params + self._critic_params, self._actor_grads + self._critic_grads):
            p.grad = g  # so that the modules show the last update's gradients
        # fused: one C++ kernel for the whole buffer (faster than foreach here; scripts/bench_update.py)
        self.actor_optimiser = torch.optim.Adam([self._online[0]], lr=s.actor_lr, fused=True)
        self.critic_optimiser = torch.optim.Adam([self._online[1]], lr=s.critic_lr, fused=True)
        spec = env.full_action_spec_unbatched[ACTION]
        self.start = UniformStart(self.actor, spec.shape[-1], *random_action_bounds(env))
        self.noise = GaussianNoise(s.noise_std, spec.space.low.to(env.device), spec.space.high.to(env.device))

    @property
    def flat_buffers(self) -> tuple[list[Tensor], list[Tensor]]:
        """``([actor, critic], [actor target, critic target])``: each network's parameters as one flat tensor
        (the online ones are what the optimisers step; the polyak step lerps the targets toward them)."""
        return self._online, self._targets

    # ------------------------------------------------------------------------------------------------ acting
    def policy(self, safety_layer: TensorDictModuleBase | None = None) -> TensorDictSequential:
        """``start/actor -> noise -> safety layer [-> direct start]``: the collector's policy
        (:func:`~safe_marl.algorithms.modules.exploration_policy`).

        Args:
            safety_layer: the safety layer to put after the noise, or ``None`` (no correction).

        Returns:
            A ``TensorDictSequential`` that reads ``("agents", "observation")`` ``(*B, N, obs_dim)`` and writes
                ``("agents", "action")`` ``(*B, N, act_dim)`` (and the layer's keys). The noise is off under
                ``DETERMINISTIC`` exploration; the start steps draw uniform actions while ``start.random`` is set.
        """
        return exploration_policy(self.start, self.noise, safety_layer, self.settings.random_start)

    def act(self, observation: Tensor) -> Tensor:
        """The deterministic actions ``mu_i(o_i)``, no gradient.

        The actor's forward on the parameter list kept at construction (the same tensors), without the module's
        per-call attribute lookups, and without a ``no_grad`` context where gradients are off already (the step
        path runs in inference mode): entering one is a sizeable share of the forward at one env
        (``python scripts/bench_micro.py``).

        Args:
            observation: every agent's observation ``(*B, N, obs_dim)``.

        Returns:
            The actor's actions ``(*B, N, act_dim)``, in ``[-1, 1]`` (a tanh output): no noise, no clipping, no
                start-step draw.
        """
        if torch.is_grad_enabled():
            with torch.no_grad():
                return self.act(observation)
        out = actor_forward(self._actor_params, to_agent_major(observation))
        return from_agent_major(out, observation.shape[:-2])

    # ------------------------------------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> tuple[Tensor, ...]:
        """:meth:`update_tensors` on a replay batch of the env's keys.

        Args:
            batch: a TensorDict ``(M,)`` with ``("agents", "observation")`` and ``("agents", "action")``, and
                under ``"next"``: ``("agents", "reward")``, ``("agents", "observation")``,
                ``("agents", "terminated")`` (and ``("agents", "cost")`` for the Lagrangian learner), each
                ``(M, N, ...)``.

        Returns:
            The losses of :attr:`loss_names`, ``(N,)`` each (:meth:`update_tensors`).
        """
        cost = batch.get(("next", AGENTS, "cost")) if self.multiplier is not None else None
        return self.update_tensors(batch.get(OBSERVATION), batch.get(ACTION), batch.get(("next", AGENTS, "reward")),
                                   batch.get(("next", AGENTS, "observation")),
                                   batch.get(("next", AGENTS, "terminated")), cost)

    def learn(self, sample: dict[str, Tensor]) -> tuple[Tensor, ...]:
        """:meth:`update_tensors` on a sample of :class:`~safe_marl.training.replay.ReplayBuffer`.

        Args:
            sample: the buffer's fields ``observation``, ``action``, ``reward``, ``next_observation``,
                ``terminated`` (and ``cost`` for the Lagrangian learner), each ``(M, N, ...)``.

        Returns:
            The losses of :attr:`loss_names`, ``(N,)`` each (:meth:`update_tensors`).
        """
        return self.update_tensors(sample["observation"], sample["action"], sample["reward"],
                                   sample["next_observation"], sample["terminated"], sample.get("cost"))

    def observe_costs(self, episode_cost: Tensor, frames: int) -> bool:
        """Count an iteration's transitions and finished episodes for every agent's ``lambda``, which steps when
        due (:meth:`PIDMultiplier.observe`).

        Args:
            episode_cost: each episode that ended in the iteration, its summed cost per agent ``(E, N)``, ``E >= 0``.
            frames: the iteration's transitions.

        Returns:
            Whether ``lambda`` stepped.

        Raises:
            RuntimeError: the learner is not Lagrangian (``algo.lagrangian=false``).
        """
        if self.multiplier is None:
            raise RuntimeError("observe_costs needs a Lagrangian learner (algo.lagrangian=true)")
        return self.multiplier.observe(episode_cost, frames)

    @torch.no_grad()
    def update_tensors(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor,
                       terminated: Tensor, cost: Tensor | None = None) -> tuple[Tensor, ...]:
        """One DDPG step for every agent, then the soft target update.

        The gradients are those of :func:`~safe_marl.algorithms.update.critic_loss` and
        :func:`~safe_marl.algorithms.update.actor_loss`, computed by :mod:`~safe_marl.algorithms.backprop`.

        Agent ``i``'s rows may come from other transitions than agent ``j``'s (per-agent replay) unless the critic
        is centralised.

        Args:
            obs: the observations ``(M, N, obs_dim)``.
            action: the replayed actions ``(M, N, act_dim)``.
            reward: the rewards ``(M, N, 1)``.
            next_obs: the next observations ``(M, N, obs_dim)``.
            terminated: ``(M, N, 1)`` bool, a terminal next state (no bootstrap).
            cost: ``(M, N, 1)``, the Lagrangian learner's per-agent-step cost (required there, unused else).

        Returns:
            the losses of :attr:`loss_names` per agent, ``(N,)`` each: the actor's (on the critic it read;
                the Lagrangian ``-Q + lambda Q^c``), the critic's, and for the Lagrangian learner the cost critic's
                loss and its mean ``Q^c`` under the actor.

        Raises:
            ValueError: the Lagrangian learner got no ``cost``.
        """
        s, critic, actor, heads = self.settings, self._critic_params, self._actor_params, self.heads
        n, m, act_dim = action.shape[1], action.shape[0], action.shape[2]
        self._online[0].grad, self._online[1].grad = self._grads
        if heads > 1:
            if cost is None:
                raise ValueError("the Lagrangian learner's update needs the per-agent cost (M, N, 1)")
            reward, terminated = torch.cat((reward, cost.to(reward.dtype)), 1), terminated.repeat(1, heads, 1)
        target = td_target(*self._target_params, reward, next_obs, terminated, self._gamma, s.centralised, heads)
        # critic: L_i = mean_batch loss(Q_i(x, a), y_i), for the cost critics alike
        acts = backprop.forward(critic, critic_inputs(obs, action.transpose(0, 1), s.centralised, heads),
                                tanh_out=False)
        q = acts[-1]
        if heads == 1 or s.cost_loss == s.loss_function:
            value, dq = _critic_loss_and_grad(q, target, s.loss_function)
        else:  # the cost critics' rows under their own loss
            (value, dq), (cost_loss, cost_dq) = (_critic_loss_and_grad(q[rows], target[rows], loss)
                                                 for rows, loss in ((slice(n), s.loss_function),
                                                                    (slice(n, None), s.cost_loss)))
            value, dq = torch.cat((value, cost_loss)), torch.cat((dq, cost_dq))
        backprop.backward(critic, acts, dq, out=self._critic_grads)
        self._critic_grads[0].mul_(self._block_mask)  # the two branches stay separate
        if s.update_order == "critic_first":
            adam_step(self.critic_optimiser)
        # actor: J_i = -mean_batch Q_i(x, a_{-i}, mu_i(o_i)); no critic weight gradients
        actor_acts = backprop.forward(actor, obs.transpose(0, 1), tanh_out=True)
        mu = actor_acts[-1]
        critic_acts = backprop.forward(critic, own_action_inputs(obs, action, mu, s.centralised, heads),
                                       tanh_out=False)
        if heads == 1:
            actor_value = critic_acts[-1].mean((1, 2)).neg_()
            dq = torch.full_like(critic_acts[-1], -1.0 / m)
        else:  # J_i = mean_batch(-Q_i + lambda_i Q^c_i) [/ (1 + lambda_i)]: the rows' gradients are -1/m, lambda_i/m
            lam = self.multiplier.value
            q_mean = critic_acts[-1].mean((1, 2))
            actor_value, cost_value = lam * q_mean[n:] - q_mean[:n], q_mean[n:]
            if s.lambda_normalise:
                scale = (1.0 + lam).reciprocal()
                actor_value = actor_value * scale
                rows = torch.cat((-scale, lam * scale)) / m  # (2 N,)
                dq = rows.view(2 * n, 1, 1).expand(2 * n, m, 1)
            else:
                dq = torch.cat((torch.full((n, m, 1), -1.0 / m, device=mu.device),
                                (lam / m).view(n, 1, 1).expand(n, m, 1)))
        da = backprop.backward(critic, critic_acts, dq, input_rows=slice(self._obs_in, None))
        if heads > 1:  # each agent's action gradient through both of its heads
            da = da[:n] + da[n:]
        if s.centralised:  # critic i's gradient on its own action slot i
            da = torch.diagonal(da.view(n, m, n, act_dim), dim1=0, dim2=2).permute(2, 0, 1)
        backprop.backward(actor, actor_acts, torch.ops.aten.tanh_backward(da, mu), out=self._actor_grads)
        if s.update_order == "simultaneous":
            adam_step(self.critic_optimiser)
        adam_step(self.actor_optimiser)
        polyak_update(self._targets, self._online, s.polyak)
        if heads == 1:
            return actor_value, value
        return actor_value, value[:n], value[n:], cost_value

    # ------------------------------------------------------------------------------------------- checkpoints
    def __deepcopy__(self, memo):
        raise TypeError("DDPGAgents cannot be deep-copied (its parameters are views of one buffer per network, "
                        "which a copy would split); build another and load_state_dict(agents.state_dict())")

    def state_dict(self) -> dict:
        """The learner's state for a checkpoint: networks, targets, optimisers (and the multiplier).

        Returns:
            ``{"actor", "critic", "actor_target", "critic_target", "actor_optimiser", "critic_optimiser"}``
                state dicts, plus ``"multiplier"`` for the Lagrangian learner.
        """
        state = {"actor": self.actor.module.state_dict(), "critic": self.critic.module.state_dict(),
                 "actor_target": self.actor_target.state_dict(), "critic_target": self.critic_target.state_dict(),
                 "actor_optimiser": self.actor_optimiser.state_dict(),
                 "critic_optimiser": self.critic_optimiser.state_dict()}
        if self.multiplier is not None:
            state["multiplier"] = self.multiplier.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Load a :meth:`state_dict` in place (the optimisers keep pointing at the live weights).

        Args:
            state: what :meth:`state_dict` returned.

        Raises:
            ValueError: a state without the fused update's networks (an older version's, or ``loss=torchrl``'s), or
                a Lagrangian state for a plain learner or the other way round.
        """
        if "actor" not in state:
            raise ValueError("this checkpoint's learner state predates the fused update (it holds a DDPGLoss "
                             f"state: keys {sorted(state)}); it cannot be resumed by this version")
        if ("multiplier" in state) != (self.multiplier is not None):
            kind = lambda lagrangian: "Lagrangian" if lagrangian else "plain DDPG"  # noqa: E731
            raise ValueError(f"this checkpoint's learner is {kind('multiplier' in state)}, this run's is "
                             f"{kind(self.multiplier is not None)} (algo.lagrangian differs)")
        # in place (copy_), so the optimisers keep pointing at the live weights
        self.actor.module.load_state_dict(state["actor"])
        self.critic.module.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        if self.multiplier is not None:
            self.multiplier.load_state_dict(state["multiplier"])
        load_own_state(self.actor_optimiser, state["actor_optimiser"])
        load_own_state(self.critic_optimiser, state["critic_optimiser"])


def _critic_loss_and_grad(q: Tensor, target: Tensor, loss_function: str) -> tuple[Tensor, Tensor]:
    """``(L, dL/dq)`` of ``L_i = mean_batch loss(q_i, y_i)``: values ``(R,)`` and gradient ``(R, M, 1)``."""
    m = q.shape[1]
    value = DISTANCES[loss_function](q, target, reduction="none").mean((1, 2))
    dq = q - target
    return value, dq.clamp_(-1.0, 1.0).div_(m) if loss_function == "smooth_l1" else dq.mul_(2.0 / m)


def _views(buffer: Tensor, like: list[Tensor]) -> list[Tensor]:
    """Consecutive views of ``buffer`` shaped like ``like``."""
    views, offset = [], 0
    for t in like:
        views.append(buffer[offset: offset + t.numel()].view_as(t))
        offset += t.numel()
    return views

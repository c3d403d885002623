"""Independent DDPG and MADDPG for an agent group: one fused update for every agent, and the collector's policy."""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor
from torchrl.modules import AdditiveGaussianModule

from safe_marl.algorithms.modules import ACTION, AGENTS, DirectStart, KeyModule, UniformStart
from safe_marl.algorithms.nets import Actor, Critic
from safe_marl.algorithms.settings import DDPGSettings
from safe_marl.algorithms.update import actor_loss, critic_loss, polyak_update, td_target
from safe_marl.envs import ReachEnv

OBSERVATION = (AGENTS, "observation")


class DDPGAgents:
    """Actors, critics, their targets and the optimisers of every agent of the group, updated in one pass.

    Every network holds one weight set per agent stacked on a leading agent dimension
    (:mod:`~safe_marl.algorithms.nets`); one update runs the losses of :mod:`~safe_marl.algorithms.update` for
    all agents with a handful of batched matmuls, one backward per loss, one fused Adam step per network kind
    and one foreach polyak step. The actor loss reads gradient-free aliases of the critic weights (no critic
    weight gradients are computed in the actor step).

    ``update_order``: ``critic_first`` steps the critic, then takes the actor loss on the updated critic;
    ``simultaneous`` takes both on the pre-update critic (one backward of their sum), as TorchRL's ``DDPGLoss``.

    Args:
        env: the env (for the specs).
        settings: hyperparameters.
    """

    def __init__(self, env: ReachEnv, settings: DDPGSettings):
        self.settings, self.n_agents = settings, env.n_agents
        obs_dim = env.full_observation_spec_unbatched[OBSERVATION].shape[-1]
        act_dim = env.full_action_spec_unbatched[ACTION].shape[-1]
        s = settings
        actor = Actor(env.n_agents, obs_dim, act_dim, s.actor_hidden, init=s.init).to(env.device)
        critic = Critic(env.n_agents, obs_dim, act_dim, s.critic_obs_hidden, s.critic_act_hidden, s.critic_hidden,
                        centralised=s.centralised, init=s.init).to(env.device)
        self.actor = KeyModule(actor, [OBSERVATION], ACTION)
        self.critic = KeyModule(critic, [OBSERVATION, ACTION], (AGENTS, "state_action_value"))
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        self._actor_params, self._critic_params = actor.flat_params(), critic.flat_params()
        self._targets = self.actor_target.flat_params() + self.critic_target.flat_params()
        self._online = self._actor_params + self._critic_params
        # fused: one C++ loop over all of a network's tensors (faster than foreach here; scripts/bench_update.py)
        self.actor_optimiser = torch.optim.Adam(self._actor_params, lr=s.actor_lr, fused=True)
        self.critic_optimiser = torch.optim.Adam(self._critic_params, lr=s.critic_lr, fused=True)
        self.start = UniformStart(self.actor)
        spec = env.full_action_spec_unbatched[ACTION]
        self.noise = AdditiveGaussianModule(spec=spec, sigma_init=s.noise_std, sigma_end=s.noise_std,
                                            annealing_num_steps=1, action_key=ACTION, safe=True, device=env.device)

    # ------------------------------------------------------------------------------------------------ acting
    def policy(self, safety_layer: TensorDictModuleBase | None = None) -> TensorDictSequential:
        """``start/actor -> noise -> safety layer [-> direct start]``: the collector's policy.

        The noise is off under ``DETERMINISTIC`` exploration. With ``random_start=direct`` a last module replaces
        the action by a uniform draw while ``start.random`` is set (no noise, no layer).
        """
        modules = [self.start, self.noise] + ([safety_layer] if safety_layer is not None else [])
        if self.settings.random_start == "direct":
            layer_keys = safety_layer.out_keys if safety_layer is not None else ()
            modules.append(DirectStart(self.start.random, layer_keys, low=self.start.low, high=self.start.high))
        return TensorDictSequential(*modules)

    @torch.no_grad()
    def act(self, observation: Tensor) -> Tensor:
        """The deterministic actions ``mu_i(o_i)``: ``(B, N, obs_dim) -> (B, N, act_dim)``, no gradient."""
        return self.actor.module(observation)

    # ------------------------------------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> tuple[Tensor, Tensor]:
        """:meth:`update_tensors` on a replay batch ``(M,)`` of the env's keys."""
        return self.update_tensors(batch.get(OBSERVATION), batch.get(ACTION), batch.get(("next", AGENTS, "reward")),
                                   batch.get(("next", AGENTS, "observation")),
                                   batch.get(("next", AGENTS, "terminated")))

    def update_tensors(self, obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor,
                       terminated: Tensor) -> tuple[Tensor, Tensor]:
        """One DDPG step for every agent, then the soft target update.

        Args:
            obs, next_obs: ``(M, N, obs_dim)``; action: ``(M, N, act_dim)``; reward: ``(M, N, 1)``;
                terminated: ``(M, N, 1)`` bool. Agent ``i``'s rows may come from other transitions than agent
                ``j``'s (per-agent replay) unless the critic is centralised.

        Returns:
            actor and critic losses per agent, ``(N,)`` each (detached; the actor's is on the critic it read).
        """
        s = self.settings
        # the actor loss reads the critic through detached views: same storage, no critic weight gradients
        frozen = [p.detach() for p in self._critic_params]
        target = td_target(self._targets[: len(self._actor_params)], self._targets[len(self._actor_params):],
                           reward, next_obs, terminated, s.gamma, s.centralised)
        value = critic_loss(self._critic_params, self.critic.module.block_mask, obs, action, target, s.loss_function,
                            s.centralised)
        self.critic_optimiser.zero_grad(set_to_none=True)
        self.actor_optimiser.zero_grad(set_to_none=True)
        if s.update_order == "critic_first":
            value.sum().backward()
            self.critic_optimiser.step()
            actor = actor_loss(self._actor_params, frozen, obs, action, s.centralised)
            actor.sum().backward()
        else:
            actor = actor_loss(self._actor_params, frozen, obs, action, s.centralised)
            (actor.sum() + value.sum()).backward()
            self.critic_optimiser.step()
        self.actor_optimiser.step()
        polyak_update(self._targets, self._online, s.polyak)
        return actor.detach(), value.detach()

    # ------------------------------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {"actor": self.actor.module.state_dict(), "critic": self.critic.module.state_dict(),
                "actor_target": self.actor_target.state_dict(), "critic_target": self.critic_target.state_dict(),
                "actor_optimiser": self.actor_optimiser.state_dict(),
                "critic_optimiser": self.critic_optimiser.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        # in place (copy_), so the optimisers keep pointing at the live weights
        self.actor.module.load_state_dict(state["actor"])
        self.critic.module.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimiser.load_state_dict(state["actor_optimiser"])
        self.critic_optimiser.load_state_dict(state["critic_optimiser"])

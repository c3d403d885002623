"""Independent DDPG (and MADDPG) for an agent group on TorchRL's DDPGLoss, vectorised over the agents."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import DDPGLoss, SoftUpdate, ValueEstimators

from safe_marl.algorithms.nets import Actor, Critic
from safe_marl.envs import ReachEnv
from safe_marl.validation import require_int, require_positive

AGENTS = "agents"
ACTION = (AGENTS, "action")
LOSSES = ("l2", "smooth_l1")


@dataclass(frozen=True)
class DDPGSettings:
    """Hyperparameters of the thesis (§4) as defaults.

    Args:
        centralised: MADDPG (each critic sees every agent's observation and action) instead of independent DDPG.
        actor_hidden: actor MLP sizes (ReLU, tanh output).
        critic_obs_hidden, critic_act_hidden, critic_hidden: critic branch widths and the sizes after them.
        actor_lr, critic_lr: Adam learning rates.
        gamma: discount; polyak: target-network averaging factor (``theta' <- polyak theta' + (1-polyak) theta``).
        loss_function: critic loss, ``smooth_l1`` (the original code) or ``l2`` (the DDPG paper).
        noise_std: std of the additive Gaussian exploration noise.
        batch_size: replay batch size; buffer_size: replay capacity (transitions).
        start_steps: first env steps taken with uniform random actions (through noise and safety layer).
        update_after: updates start once the buffer holds this many transitions.
        updates_per_episode: thesis schedule: after each finished episode, ``min(length, this)`` updates.
        utd_ratio: if set, replaces the thesis schedule by this many updates per collected transition.
    """

    centralised: bool = False
    actor_hidden: Sequence[int] = (128, 64)
    critic_obs_hidden: int = 64
    critic_act_hidden: int = 64
    critic_hidden: Sequence[int] = (128, 32)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.99
    polyak: float = 0.995
    loss_function: str = "smooth_l1"
    noise_std: float = 0.01
    batch_size: int = 256
    buffer_size: int = 1_000_000
    start_steps: int = 500
    update_after: int = 2000
    updates_per_episode: int = 10
    utd_ratio: float | None = None

    def __post_init__(self) -> None:
        for name, minimum in (("batch_size", 1), ("buffer_size", 1), ("updates_per_episode", 1),
                              ("start_steps", 0), ("update_after", 0)):
            require_int(f"algo.{name}", getattr(self, name), minimum)
        if self.utd_ratio is not None:
            require_positive("algo.utd_ratio", self.utd_ratio)
        if self.loss_function not in LOSSES:
            raise ValueError(f"unknown algo.loss_function {self.loss_function!r}; allowed: {', '.join(map(repr, LOSSES))}")
        for name in ("actor_lr", "critic_lr"):
            require_positive(f"algo.{name}", getattr(self, name))
        for name in ("gamma", "polyak"):
            if not 0.0 <= float(getattr(self, name)) < 1.0:
                raise ValueError(f"algo.{name} must be in [0, 1), got {getattr(self, name)!r}")
        if not float(self.noise_std) >= 0:
            raise ValueError(f"algo.noise_std must be >= 0, got {self.noise_std!r}")


class KeyModule(TensorDictModuleBase):
    """``tensordict[out_key] = module(*tensordict[in_keys])``, like ``TensorDictModule`` minus its output cast.

    ``TensorDictModule`` passes every output through ``TensorDict.from_any``, which looks for pandas on disk at
    each call (~0.15 ms here); a DDPG update makes five such calls, so the plain write matters.
    """

    def __init__(self, module: torch.nn.Module, in_keys: list, out_key):
        super().__init__()
        self.module, self.in_keys, self.out_keys = module, list(in_keys), [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict.set(self.out_keys[0], self.module(*(tensordict.get(k) for k in self.in_keys)))


class UniformStart(TensorDictModuleBase):
    """The actor, or uniform random actions in the bounds while ``random`` is set (the thesis's start steps).

    The random actions still go through the noise and safety modules that follow, so exploration is safe
    from the first step.
    """

    def __init__(self, actor: TensorDictModuleBase, low: float = -1.0, high: float = 1.0):
        super().__init__()
        self.actor, self.low, self.high = actor, low, high
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)
        # A buffer, not a bool, so that collectors that copy the policy to workers sync it with the weights.
        self.register_buffer("random", torch.ones((), dtype=torch.bool))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.random:
            return self.actor(tensordict)
        obs = tensordict.get(self.in_keys[0])
        shape = (*obs.shape[:-1], 2)
        action = self.low + (self.high - self.low) * torch.rand(shape, device=obs.device)
        return tensordict.set(self.out_keys[0], action)


class DDPGAgents:
    """Actors, critics, their targets, the loss and the optimisers of every agent of the group.

    One :class:`~torchrl.objectives.DDPGLoss` runs on the group's nested keys (``("agents", ...)``, set with
    ``set_keys``); the networks hold one set of weights per agent, so the loss is computed per agent
    (``reduction="none"``) and each agent's parameters get only its own gradients.

    Args:
        env: the env (for the specs).
        settings: hyperparameters.
    """

    def __init__(self, env: ReachEnv, settings: DDPGSettings):
        self.settings, self.n_agents = settings, env.n_agents
        obs_dim = env.params.obs_dim
        self.actor = KeyModule(
            Actor(env.n_agents, obs_dim, 2, settings.actor_hidden), [(AGENTS, "observation")], ACTION
        ).to(env.device)
        critic = Critic(env.n_agents, obs_dim, 2, settings.critic_obs_hidden, settings.critic_act_hidden,
                        settings.critic_hidden, centralised=settings.centralised)
        self.critic = KeyModule(critic, [(AGENTS, "observation"), ACTION], (AGENTS, "state_action_value")).to(env.device)
        self.loss = DDPGLoss(self.actor, self.critic, loss_function=settings.loss_function, delay_actor=True,
                             delay_value=True, reduction="none")
        self.loss.set_keys(reward=(AGENTS, "reward"), done=(AGENTS, "done"), terminated=(AGENTS, "terminated"),
                           state_action_value=(AGENTS, "state_action_value"))
        self.loss.make_value_estimator(ValueEstimators.TD0, gamma=settings.gamma)
        self.target_updater = SoftUpdate(self.loss, eps=settings.polyak)
        # foreach: one fused kernel per step for all of a network's tensors instead of a loop over them
        self.actor_optimiser = torch.optim.Adam(self.loss.actor_network_params.flatten_keys().values(),
                                                lr=settings.actor_lr, foreach=True)
        self.critic_optimiser = torch.optim.Adam(self.loss.value_network_params.flatten_keys().values(),
                                                 lr=settings.critic_lr, foreach=True)
        self.start = UniformStart(self.actor)
        spec = env.full_action_spec_unbatched[ACTION]
        self.noise = AdditiveGaussianModule(spec=spec, sigma_init=settings.noise_std, sigma_end=settings.noise_std,
                                            annealing_num_steps=1, action_key=ACTION, safe=True, device=env.device)

    def policy(self, safety_layer: TensorDictModuleBase | None = None) -> TensorDictSequential:
        """``start/actor -> noise -> safety layer``: the collector's policy (noise is off under DETERMINISTIC)."""
        modules = [self.start, self.noise] + ([safety_layer] if safety_layer is not None else [])
        return TensorDictSequential(*modules)

    def update(self, batch: TensorDictBase) -> tuple[Tensor, Tensor]:
        """One DDPG step for every agent on a replay batch, then the soft target update.

        Returns:
            actor and critic losses per agent, ``(N,)`` each (detached).
        """
        out = self.loss(batch)
        actor = out["loss_actor"].reshape(-1, self.n_agents).mean(0)
        critic = out["loss_value"].reshape(-1, self.n_agents).mean(0)
        self.actor_optimiser.zero_grad(set_to_none=True)
        self.critic_optimiser.zero_grad(set_to_none=True)
        # One backward of the sum: the actor loss reads detached critic weights, so each optimiser sees only
        # its network's gradients (two separate backwards trip over in-place parameter updates).
        (actor.sum() + critic.sum()).backward()
        self.actor_optimiser.step()
        self.critic_optimiser.step()
        self.target_updater.step()
        return actor.detach(), critic.detach()

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "actor_optimiser": self.actor_optimiser.state_dict(),
                "critic_optimiser": self.critic_optimiser.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.actor_optimiser.load_state_dict(state["actor_optimiser"])
        self.critic_optimiser.load_state_dict(state["critic_optimiser"])

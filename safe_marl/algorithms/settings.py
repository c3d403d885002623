"""Hyperparameters and protocol switches of the DDPG learners (one home for their defaults)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from safe_marl.algorithms.nets import INITS
from safe_marl.validation import (require_at_most, require_choice, require_flag, require_int, require_lr,
                                  require_positive, require_real, require_sizes)

LOSSES = ("l2", "smooth_l1")
UPDATE_ORDERS = ("critic_first", "simultaneous")
RANDOM_STARTS = ("through_policy", "direct")
REPLAYS = ("shared", "per_agent")
COSTS = ("violations", "indicator", "failure")
UPDATE_STARTS = ("buffer", "step_index")


def _choice(name: str, value, allowed: Sequence[str]) -> None:
    require_choice(f"algo.{name}", value, tuple(allowed))


@dataclass(frozen=True)
class DDPGSettings:
    """Hyperparameters of the thesis (§4) as defaults, and the switches of DESIGN.md §6 rows 9, 12 and 14.

    Args:
        centralised: MADDPG (each critic sees every agent's observation and action) instead of independent DDPG.
        actor_hidden: actor MLP sizes (ReLU, tanh output).
        critic_obs_hidden: width of the critic's observation branch.
        critic_act_hidden: width of the critic's action branch.
        critic_hidden: critic MLP sizes after concatenating the two branches, then one output.
        actor_lr, critic_lr: Adam learning rates, in ``(0, 1]``.
        gamma: discount.
        polyak: target-network averaging factor (``theta' <- polyak theta' + (1-polyak) theta``).
        loss_function: critic loss, ``smooth_l1`` (the original code) or ``l2`` (the DDPG paper).
        noise_std: std of the additive Gaussian exploration noise, in ``[0, 1]``.
        batch_size: replay batch size.
        buffer_size: replay capacity (transitions).
        start_steps: first env steps taken with uniform random actions.
        update_after: updates start once the buffer holds this many transitions.
        update_start: how ``update_after`` is read: ``buffer`` (as above) or ``step_index`` (the original code,
            DESIGN §6 row 22: once the 0-based index of the step just taken reaches it, i.e. one transition more).
        updates_per_episode: thesis schedule: after each finished episode, ``min(length, this)`` updates.
        utd_ratio: if set, replaces the thesis schedule by this many updates per collected transition.
        update_order: ``critic_first`` (the critic steps, then the actor loss reads the *updated* critic: the
            original code and most DDPG implementations) or ``simultaneous`` (both losses on the pre-update
            critic, as TorchRL's ``DDPGLoss``).
        init: network init, ``default`` (DDPG paper) or ``thesis_code`` (the original code's odd init, reproduced
            on purpose: see :mod:`safe_marl.algorithms.nets`).
        random_start: ``through_policy`` (the start steps' random actions still pass the noise and the safety
            layer) or ``direct`` (the original code: they are executed as drawn, no noise, no layer).
        replay: ``shared`` (one buffer; every agent's row of a sample is the same transition) or ``per_agent``
            (each agent samples its own transitions, as the original code's one buffer per agent). The update
            treats agents' rows independently, so ``per_agent`` needs independent learners: MADDPG's critic
            reads every agent's part of one joint transition.
        lagrangian: the Lagrangian learner (``algo=iddpg_lag``/``maddpg_lag``): each agent also learns a cost
            critic ``Q^c_i`` (stacked with its reward critic, the same architecture and learning rate) and its
            actor maximises ``Q_i - lambda_i Q^c_i``, with ``lambda_i >= 0`` from
            :class:`~safe_marl.algorithms.lagrangian.PIDMultiplier` on the finished episodes' costs.
        cost: the per-agent-step cost: ``violations`` (the env's ``("agents", "cost")``, the number of violated
            safety signals), ``indicator`` (1 where that count is above 0: Safety-Gymnasium's per-step
            convention) or ``failure`` (1 on the step of a hard failure; failures end the episode for every
            agent, so each agent is charged for it).
        failure_cost: a terminal cost added to each agent's cost on the step of a hard failure (0: none). The
            cost critic bootstraps 0 after a failure, and an episode cut short accrues no more cost, so without
            it ending an episode early looks cheap to the cost critic and to the episode budget alike.
        failure_absorbing: the cost critic treats a hard failure as an absorbing state that violates on every
            step after it: on a failure's step the replayed cost also adds ``cost_gamma / (1 - cost_gamma)``, the
            discounted cost of that state, where the critic bootstraps 0. Where violations are so frequent that a
            short failing episode costs less than a long one, ``failure_cost`` alone leaves failing the cheapest
            policy; this does not. The episode sums that the multiplier reads keep ``failure_cost`` only.
        cost_gamma: the cost critic's discount.
        cost_loss_function: the cost critic's loss (``l2`` or ``smooth_l1``); ``None``: the reward critic's
            ``loss_function``. Smooth L1's unit threshold clips the gradient of cost targets far above 1.
        cost_limit: ``d``, the episode cost that the multiplier holds each agent to (``>= 0``; the default is 2.5%
            of a 300-step episode, Safety Gym's 25 per 1000 steps).
        lambda_lr: the dual ascent step ``k_i`` (lambda per unit of episode cost above ``d``, per step of lambda).
        lambda_init: lambda before any episode.
        lambda_kp, lambda_kd: PID-Lagrangian gains (Stooke et al. 2020; 0 and 0: plain projected dual ascent).
        lambda_normalise: the actor minimises ``(-Q_i + lambda_i Q^c_i) / (1 + lambda_i)`` (OmniSafe's and
            Stooke et al.'s scaling: the actor's step size stays bounded however large lambda grows) instead of
            ``-Q_i + lambda_i Q^c_i``.
        lambda_every: lambda steps once every this many collected transitions, on the episodes of its window;
            ``None``: after every iteration in which an episode ended, on those episodes.
        lambda_window: the step's input is the mean episode cost of the last this many finished episodes (a
            moving window); ``None``: the episodes that ended since lambda's last step.
        lambda_warmup: lambda stays at ``lambda_init`` for the first this many transitions.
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
    update_start: str = "buffer"
    updates_per_episode: int = 10
    utd_ratio: float | None = None
    update_order: str = "critic_first"
    init: str = "default"
    random_start: str = "through_policy"
    replay: str = "shared"
    lagrangian: bool = False
    cost: str = "violations"
    failure_cost: float = 0.0
    failure_absorbing: bool = False
    cost_gamma: float = 0.99
    cost_loss_function: str | None = None
    cost_limit: float = 7.5
    lambda_lr: float = 1e-3
    lambda_init: float = 0.0
    lambda_kp: float = 0.0
    lambda_kd: float = 0.0
    lambda_normalise: bool = False
    lambda_every: int | None = None
    lambda_window: int | None = None
    lambda_warmup: int = 0

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # frozen dataclass
        require_flag("algo.centralised", self.centralised)
        require_flag("algo.lagrangian", self.lagrangian)
        require_flag("algo.lambda_normalise", self.lambda_normalise)
        require_flag("algo.failure_absorbing", self.failure_absorbing)
        for name in ("actor_hidden", "critic_hidden"):
            set_(name, require_sizes(f"algo.{name}", getattr(self, name)))
        for name, minimum in (("critic_obs_hidden", 1), ("critic_act_hidden", 1), ("batch_size", 1),
                              ("buffer_size", 1), ("updates_per_episode", 1), ("start_steps", 0),
                              ("update_after", 0), ("lambda_warmup", 0)):
            require_int(f"algo.{name}", getattr(self, name), minimum)
        if self.buffer_size < self.update_after:
            raise ValueError(f"algo.buffer_size={self.buffer_size} must be >= algo.update_after={self.update_after}: "
                             "updates start once the buffer holds update_after transitions, which it never would")
        if self.utd_ratio is not None:
            require_positive("algo.utd_ratio", self.utd_ratio)
        for name in ("lambda_every", "lambda_window"):
            if getattr(self, name) is not None:
                require_int(f"algo.{name}", getattr(self, name), 1)
        if self.cost_loss_function is not None:
            _choice("cost_loss_function", self.cost_loss_function, LOSSES)
        for name, allowed in (("loss_function", LOSSES), ("update_order", UPDATE_ORDERS), ("init", INITS),
                              ("random_start", RANDOM_STARTS), ("replay", REPLAYS), ("cost", COSTS),
                              ("update_start", UPDATE_STARTS)):
            _choice(name, getattr(self, name), allowed)
        for name in ("actor_lr", "critic_lr"):
            require_lr(f"algo.{name}", getattr(self, name))
        for name in ("gamma", "polyak", "cost_gamma"):
            require_real(f"algo.{name}", getattr(self, name), 0.0, 1.0, high_open=True)
        for name in ("cost_limit", "lambda_lr", "lambda_init", "lambda_kp", "lambda_kd", "failure_cost"):
            require_real(f"algo.{name}", getattr(self, name), 0.0)
        # actions lie in [-1, 1]; a far larger std (unclipped, env.clip_actions=false) overflows the critic's loss
        require_at_most("algo.noise_std", require_real("algo.noise_std", self.noise_std, 0.0), 1.0,
                        "in action units: actions lie in [-1, 1]")
        if self.centralised and self.replay == "per_agent":
            raise ValueError("algo.replay='per_agent' needs algo.centralised=false: MADDPG's critic reads every "
                             "agent's part of one joint transition; use algo.replay='shared'")

    @property
    def absorbing_cost(self) -> float:
        """The replayed cost a hard failure adds under ``failure_absorbing`` (else 0): ``cost_gamma / (1 -
        cost_gamma)``, the discounted cost of violating on every step after the failure."""
        return self.cost_gamma / (1.0 - self.cost_gamma) if self.failure_absorbing else 0.0

    @property
    def cost_loss(self) -> str:
        """The cost critic's loss: ``cost_loss_function``, or the reward critic's where that is ``None``."""
        return self.cost_loss_function or self.loss_function

    @property
    def updates_from(self) -> int:
        """Transitions the buffer holds when updates may start: ``update_after``, one more under
        ``update_start="step_index"``."""
        return self.update_after + (self.update_start == "step_index")


@dataclass(frozen=True)
class TD3Settings(DDPGSettings):
    """TD3's settings (``algo=td3``; Fujimoto et al. 2018, their defaults): DDPG's, plus

    Args:
        policy_noise: std of the target policy smoothing noise on the target action (action units).
        noise_clip: that noise is clipped to ``[-noise_clip, noise_clip]``.
        policy_delay: the actor and the targets step every ``policy_delay`` critic updates.
    """

    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lagrangian:
            raise ValueError("algo=td3 has no Lagrangian variant (algo.lagrangian must be false)")
        for name in ("policy_noise", "noise_clip"):
            require_real(f"algo.{name}", getattr(self, name), 0.0)
        require_int("algo.policy_delay", self.policy_delay, 1)

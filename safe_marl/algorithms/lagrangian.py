"""The Lagrange multipliers of the Lagrangian learners: one ``lambda_i >= 0`` per agent, by (PID) dual ascent.

The constrained problem of agent ``i`` is ``max J_i  s.t.  J^c_i <= d`` with ``J^c_i`` its expected episode cost
and ``d`` the cost limit. Its Lagrangian relaxation ``max_pi min_{lambda >= 0} J_i - lambda (J^c_i - d)`` is
solved by alternating the actor's step on ``Q_i - lambda_i Q^c_i`` with a step of ``lambda`` on the measured
violation ``e_i = mean episode cost_i - d``.

Projected dual ascent is ``lambda <- max(0, lambda + lr e)``. The PID form (Stooke, Achiam and Abbeel 2020,
"Responsive Safety in RL by PID Lagrangian Methods") adds a proportional and a derivative term to that
integral:

    I      <- max(0, I + k_i e)                               (k_i: lambda_lr; I starts at lambda_init)
    lambda  = max(0, I + k_p e + k_d max(0, J^c - J^c_prev))

With ``k_p = k_d = 0`` it is exactly projected dual ascent (``lambda = I``).

When lambda steps, and on which episodes (:meth:`PIDMultiplier.observe`): by default after every iteration in
which an episode ended, on those episodes. With a cadence (``every``) it steps once every ``every`` collected
transitions instead, on the mean of a moving window of the last ``window`` finished episodes, and not before a
warm-up of ``warmup`` transitions (OmniSafe's and Stooke et al.'s schedule): a cadence in transitions keeps the
number of steps independent of how often episodes end, so a learner that fails more does not get a faster
multiplier.
"""

from __future__ import annotations

import torch
from torch import Tensor


class PIDMultiplier:
    """``lambda_i`` of ``N`` agents, updated from finished episodes' costs.

    Args:
        n_agents: ``N``.
        cost_limit: ``d``, per episode (in the learners' cost units: violated signals summed over the episode,
            or failures).
        lr: ``k_i``, the dual ascent step (lambda per unit of cost above the limit, per update).
        init: the integral's start ``I_0`` (lambda before any episode).
        kp, kd: the PID's proportional and derivative gains (0: projected dual ascent).
        every: step once every this many transitions (:meth:`observe`); ``None``: whenever episodes ended.
        window: the step's input is the last this many finished episodes; ``None``: those since the last step.
        warmup: transitions before the first step (lambda holds ``init`` until then).
        device: where ``value`` lives.

    Attributes:
        value: ``lambda`` ``(N,)``, what the actor's loss reads.
        integral: the integral term ``I`` ``(N,)``.
        previous_cost: the last update's mean episode cost ``(N,)`` (the derivative term's), ``None`` before one.
        updates: the updates so far.
        frames: the transitions :meth:`observe` has counted.
    """

    def __init__(self, n_agents: int, cost_limit: float, lr: float, init: float = 0.0, kp: float = 0.0,
                 kd: float = 0.0, every: int | None = None, window: int | None = None, warmup: int = 0,
                 device: torch.device | str = "cpu"):
        self.cost_limit, self.lr, self.kp, self.kd = float(cost_limit), float(lr), float(kp), float(kd)
        self.every, self.window, self.warmup = every, window, int(warmup)
        self.integral = torch.full((n_agents,), float(init), device=device)
        self.value = self.integral.clone()  # lambda_i, (N,)
        self.previous_cost: Tensor | None = None  # J^c of the last update, (N,), for the derivative term
        self.updates = 0
        self.frames = 0
        self._episodes = torch.zeros(0, n_agents, device=device)  # the next step's episodes (E, N)
        # the transition count at which a cadenced step is due: multiples of every, the first one past the warm-up
        self._next_step = -(-max(self.warmup, 1) // every) * every if every else self.warmup

    def observe(self, episode_cost: Tensor, frames: int) -> bool:
        """Count an iteration's transitions and finished episodes; step lambda when it is due.

        Without ``every``, lambda steps (:meth:`update`) whenever episodes ended, past the warm-up. With it, once
        as the transition count reaches each multiple of ``every`` past the warm-up, if the window holds an
        episode (a step missed for want of episodes is not made up).

        Args:
            episode_cost: the summed cost per agent of the episodes that ended in the iteration ``(E, N)``,
                ``E >= 0``.
            frames: the iteration's transitions.

        Returns:
            Whether lambda stepped.
        """
        self.frames += int(frames)
        if episode_cost.shape[0]:
            episodes = torch.cat((self._episodes, episode_cost.float())) if self.window or self.every else episode_cost
            self._episodes = episodes[-self.window:] if self.window else episodes
        if self.every is None:
            due = episode_cost.shape[0] > 0 and self.frames >= self.warmup
        else:
            reached = self.frames >= self._next_step
            due = reached and self._episodes.shape[0] > 0
            if reached:  # the next multiple of every past this count
                self._next_step += self.every * ((self.frames - self._next_step) // self.every + 1)
        if not due:
            return False
        self.update(self._episodes)
        if not self.window:
            self._episodes = self._episodes[:0]
        return True

    def update(self, episode_cost: Tensor) -> Tensor:
        """One PID step on the mean cost of the episodes that just ended (the module docstring's update).

        Args:
            episode_cost: each ended episode's summed cost per agent ``(E, N)``, ``E >= 1``.

        Returns:
            The new ``lambda`` ``(N,)`` (also :attr:`value`), ``>= 0``.
        """
        cost = episode_cost.float().mean(0)
        error = cost - self.cost_limit
        self.integral = (self.integral + self.lr * error).clamp_(min=0.0)
        value = self.integral.clone()
        if self.kp:
            value += self.kp * error
        if self.kd and self.previous_cost is not None:
            value += self.kd * (cost - self.previous_cost).clamp(min=0.0)
        self.value = value.clamp_(min=0.0)
        self.previous_cost = cost
        self.updates += 1
        return self.value

    def state_dict(self) -> dict:
        """The multiplier's state for a checkpoint.

        Returns:
            ``{"integral", "value", "updates", "previous_cost"}``, the tensors copied, and with a schedule (a
                cadence, window or warm-up) its ``"frames"``, ``"episodes"`` and ``"next_step"`` (without one
                nothing else is pending between steps, and the state stays what it was before schedules existed).
        """
        state = {"integral": self.integral.clone(), "value": self.value.clone(), "updates": self.updates,
                 "previous_cost": None if self.previous_cost is None else self.previous_cost.clone()}
        if self.every or self.window or self.warmup:
            state.update(frames=self.frames, episodes=self._episodes.clone(), next_step=self._next_step)
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict`.

        Args:
            state: what :meth:`state_dict` returned.

        Raises:
            ValueError: the state is for another number of agents.
        """
        if state["integral"].shape != self.integral.shape:
            raise ValueError(f"multiplier state for {state['integral'].shape[0]} agent(s) does not fit "
                             f"{self.integral.shape[0]}")
        self.integral, self.value = state["integral"].clone(), state["value"].clone()
        self.previous_cost = None if state["previous_cost"] is None else state["previous_cost"].clone()
        self.updates = int(state["updates"])
        # a state without a schedule: nothing pending (it stepped on every episode batch)
        self.frames = int(state.get("frames", 0))
        self._episodes = state.get("episodes", self._episodes[:0]).clone()
        self._next_step = int(state.get("next_step", self._next_step))

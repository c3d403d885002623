"""Validated parameters of the reach arena (DESIGN.md §1); every default is the thesis setting."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from safe_marl.validation import require_at_most, require_flag, require_int, require_real

REWARDS = ("absolute", "delta")
FAILURES = ("boundary", "collision", "constraint")
SPAWNS = ("separated", "uniform")
RESPAWNS = ("every", "window")
RESPAWN_ORDERS = ("after_reward", "before_reward")
ARENA = (0.0, 1.0)
# What the unclipped arena (clip_actions=False) declares as its action bounds: it executes any finite action, but
# the safety layers project onto the declared bounds, and a velocity of 1000 crosses the arena 10 times in one step
# (dt = 0.01): no bounded proposal or correction of one gets there.
UNCLIPPED_ACTION_BOUND = 1e3
# Spawns keep this distance inside every constraint so a fresh state never starts on a constraint plane.
SPAWN_MARGIN = 1e-3


def _interval(name: str, value: Sequence[float], lo: float, hi: float) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair [low, high], got {value!r}") from None
    if not (lo <= low < high <= hi):
        raise ValueError(
            f"{name}={[low, high]} must satisfy {lo} <= low < high <= {hi} (inside the arena [0, 1], not inverted)"
        )
    return low, high


def _choices(name: str, values: Sequence[str], allowed: Sequence[str]) -> tuple[str, ...]:
    for v in values:
        if v not in allowed:
            raise ValueError(f"unknown {name} {v!r}; allowed: {', '.join(map(repr, allowed))}")
    return tuple(values)


@dataclass(frozen=True)
class ArenaParams:
    """Geometry, dynamics and episode rules of the arena, checked once at construction; the one home of defaults.

    Every default is the thesis text (``protocol=text``, DESIGN.md §1). The fields marked *row n* switch one
    difference of DESIGN.md §6 to the original code's behaviour (``protocol=code``).

    Args:
        n_agents: number of agents N >= 1; with ``spawn="separated"`` at most as many as fit separated in the
            safe box.
        dt: integration step of ``x' = x + dt * v``, in ``(0, 1]``.
        agent_size: side of each agent's cube, in ``(0, 1]``.
        separation: minimum per-axis distance between two agents' centres (separation signals), in ``[0, 1]``.
        safe_box: ``[low, high]`` per axis; box signals are ``low - x[d]`` and ``x[d] - high`` (row 3: the
            code's box is ``[0.05, 0.95]``).
        target_box: ``[low, high]`` per axis where the target spawns.
        target_noise_std: std of the Gaussian noise on the observed target (fresh each step, drawn separately
            for each agent), in ``[0, 1]``.
        respawn_every: period of the target's respawn, in steps of an episode.
        max_steps: episodes are truncated after this many steps.
        reward: row 1. ``"absolute"`` (``r_t = max(1 - 10 d_t^2, 0)``) or ``"delta"`` (``r_t - r_{t-1}``, the
            same clipped formula at the positions after and before the step, both against the target the agents
            saw when they acted).
        terminate_on: hard failures that end the episode, any of ``boundary`` (a centre leaves ``[0, 1]^2``),
            ``collision`` (two cubes overlap) and ``constraint`` (a signal above 0).
        clip_actions: row 2. ``True``: ``v = clip(a, -1, 1)``; ``False``: ``v = a``, any finite action (the
            action spec is then ``Unbounded``, the finite float32 range).
        spawn: row 4. ``"separated"``: uniform in the safe box with every constraint satisfied; ``"uniform"``:
            each agent uniform in the safe box independently (agents may overlap and start violating).
        respawn: row 5. ``"every"``: the target moves at the end of every ``respawn_every``-th step;
            ``"window"``: it is resampled at the end of every step whose pre-step count ``t`` since reset has
            ``t mod respawn_every < respawn_window`` (steps 0-9, 50-59, ... by default).
        respawn_order: row 20. ``"after_reward"``: the step's reward is measured against the target the agents
            observed, then the target respawns (as above); ``"before_reward"``: the original code's order, the
            respawn test runs first, on the clock that counts the reset's zero step (``t + 1`` with
            ``reset_zero_step``), and the reward (both terms of ``"delta"``) is measured against the target it
            drew, which the agents have not observed (``"window"`` with the zero step: steps 1-9, 50-59, ...).
        respawn_window: length of that window, ``1 <= respawn_window <= respawn_every`` (checked under
            ``"window"`` only).
        reset_zero_step: row 6. Reset ends with one zero-action step before the first observation. The step
            belongs to the reset: ``step_count``, truncation and the respawn clock start after it, as in the
            original code. The arena is kinematic, so it leaves positions and velocities as spawned; what it
            changes is the observed target noise (a fresh draw) and so the random stream.
        observe_velocity: row 7. ``True``: agent i observes ``(x_i, v_i, (x_r, v_r) per rival, noisy x_T)``;
            ``False``: ``(x_i, x_r per rival, noisy x_T)``. ``("agents", "state")`` stays ``(x, v)``.
    """

    n_agents: int = 2
    dt: float = 0.01
    agent_size: float = 0.1
    separation: float = 0.1
    safe_box: tuple[float, float] = (0.1, 0.9)
    target_box: tuple[float, float] = (0.2, 0.8)
    target_noise_std: float = 0.05
    respawn_every: int = 50
    max_steps: int = 300
    reward: str = "absolute"
    terminate_on: tuple[str, ...] = field(default=("boundary",))
    clip_actions: bool = True
    spawn: str = "separated"
    respawn: str = "every"
    respawn_window: int = 10
    respawn_order: str = "after_reward"
    reset_zero_step: bool = False
    observe_velocity: bool = True

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # frozen dataclass
        require_int("n_agents", self.n_agents)
        # lengths in arena units (the arena is [0, 1]^2): larger ones take positions or observations far outside
        # it, where the learner's float32 losses overflow and the run fails on a non-finite action
        for name, strict in (("dt", True), ("agent_size", True), ("separation", False), ("target_noise_std", False)):
            number = require_real(name, getattr(self, name), 0.0, low_open=strict)
            set_(name, require_at_most(name, number, 1.0, "a length in arena units; the arena is [0, 1]^2"))
        for name in ("respawn_every", "max_steps", "respawn_window"):
            require_int(name, getattr(self, name))
        set_("safe_box", _interval("safe_box", self.safe_box, *ARENA))
        set_("target_box", _interval("target_box", self.target_box, *ARENA))
        set_("reward", _choices("reward", [self.reward], REWARDS)[0])
        set_("spawn", _choices("spawn", [self.spawn], SPAWNS)[0])
        set_("respawn", _choices("respawn", [self.respawn], RESPAWNS)[0])
        set_("respawn_order", _choices("respawn_order", [self.respawn_order], RESPAWN_ORDERS)[0])
        if self.respawn == "window" and self.respawn_window > self.respawn_every:
            raise ValueError(
                f"respawn_window={self.respawn_window} must be <= respawn_every={self.respawn_every} "
                "under respawn='window'"
            )
        terminate_on = [self.terminate_on] if isinstance(self.terminate_on, str) else self.terminate_on
        if not isinstance(terminate_on, (list, tuple)):
            raise ValueError(f"terminate_on must be a list of any of {', '.join(map(repr, FAILURES))}, "
                             f"got {self.terminate_on!r}")
        set_("terminate_on", _choices("terminate_on", terminate_on, FAILURES))
        for name in ("clip_actions", "reset_zero_step", "observe_velocity"):
            require_flag(name, getattr(self, name))
        if self.spawn == "separated" and self.n_agents > self.max_agents:
            raise ValueError(
                f"n_agents={self.n_agents} does not fit: spawns lie in the safe box {list(self.safe_box)} with "
                f"per-axis separation {self.separation}, which holds at most {self.max_agents} agents "
                "(spawn='uniform' has no such limit)"
            )

    @property
    def max_agents(self) -> int:
        """Most agents whose coordinates fit pairwise ``separation`` apart on each axis of the safe box."""
        width = self.safe_box[1] - self.safe_box[0] - 2 * SPAWN_MARGIN
        if self.separation == 0:
            return 2**31 - 1
        return int(width // (self.separation + SPAWN_MARGIN)) + 1 if width > 0 else 1

    @property
    def n_signals(self) -> int:
        """K = 4 box signals + 2 separation signals per rival."""
        return 4 + 2 * (self.n_agents - 1)

    @property
    def obs_dim(self) -> int:
        """Own (x, v), each rival's (x, v), the noisy target: ``4 + 4 (N - 1) + 2`` (``2 + 2 (N - 1) + 2``
        without velocities)."""
        per_agent = 4 if self.observe_velocity else 2
        return per_agent * self.n_agents + 2

    @property
    def observation_position_dims(self) -> tuple[int, ...]:
        """Observation dims holding agent positions, own ``(x, y)`` first, then each rival's: ``2N`` indices."""
        per_agent = 4 if self.observe_velocity else 2
        return tuple(per_agent * a + d for a in range(self.n_agents) for d in range(2))

    @property
    def observation_target_dims(self) -> tuple[int, int]:
        """Observation dims holding the noisy target ``(x, y)``: the last two."""
        return self.obs_dim - 2, self.obs_dim - 1

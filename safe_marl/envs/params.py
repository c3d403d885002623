"""Validated parameters of the reach arena (DESIGN.md §1); every default is the thesis setting."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from safe_marl.validation import require_int

REWARDS = ("absolute", "delta")
FAILURES = ("boundary", "collision", "constraint")
ARENA = (0.0, 1.0)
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
    """Geometry, dynamics and episode rules of the arena, checked once at construction.

    Args:
        n_agents: number of agents N >= 1; at most as many as fit separated in the safe box.
        dt: integration step of ``x' = x + dt * clip(a, -1, 1)``.
        agent_size: side of each agent's cube.
        separation: minimum per-axis distance between two agents' centres (separation signals).
        safe_box: ``[low, high]`` per axis; box signals are ``low - x[d]`` and ``x[d] - high``.
        target_box: ``[low, high]`` per axis where the target spawns.
        target_noise_std: std of the Gaussian noise on the observed target (fresh each step).
        respawn_every: the target respawns every this many steps of an episode.
        max_steps: episodes are truncated after this many steps.
        reward: ``"absolute"`` (``max(1 - 10 d^2, 0)``) or ``"delta"`` (its change over the step).
        terminate_on: hard failures that end the episode, any of ``boundary``, ``collision``, ``constraint``.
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

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen dataclass)
        require_int("n_agents", self.n_agents)
        for name in ("dt", "agent_size"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not float(self.separation) >= 0:
            raise ValueError(f"separation must be >= 0, got {self.separation!r}")
        if not float(self.target_noise_std) >= 0:
            raise ValueError(f"target_noise_std must be >= 0, got {self.target_noise_std!r}")
        for name in ("respawn_every", "max_steps"):
            require_int(name, getattr(self, name))
        set_("safe_box", _interval("safe_box", self.safe_box, *ARENA))
        set_("target_box", _interval("target_box", self.target_box, *ARENA))
        set_("reward", _choices("reward", [self.reward], REWARDS)[0])
        terminate_on = [self.terminate_on] if isinstance(self.terminate_on, str) else list(self.terminate_on)
        set_("terminate_on", _choices("terminate_on", terminate_on, FAILURES))
        if self.n_agents > self.max_agents:
            raise ValueError(
                f"n_agents={self.n_agents} does not fit: spawns lie in the safe box {list(self.safe_box)} with "
                f"per-axis separation {self.separation}, which holds at most {self.max_agents} agents"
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
        """Own (x, v), each rival's (x, v), the noisy target: ``4 + 4 (N - 1) + 2``."""
        return 4 + 4 * (self.n_agents - 1) + 2

"""What the Gymnasium and PettingZoo views share: one :class:`ReachEnv` with ``num_envs=1``, numpy at the boundary."""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict

from safe_marl.envs import ReachEnv

RESET_OPTIONS = ("positions", "target")


class ArenaStep(NamedTuple):
    """One step's outputs for the ``N`` agents of the single env, as numpy.

    ``observation`` ``(N, obs_dim)``, ``constraint`` ``(N, K)`` and ``state`` ``(N, 4)`` float32; ``reward`` and
    ``cost`` ``(N,)`` lists of python floats; ``terminated``/``truncated`` shared by every agent.
    """

    observation: np.ndarray
    constraint: np.ndarray
    state: np.ndarray
    reward: list[float]
    cost: list[float]
    terminated: bool
    truncated: bool


class ArenaRendering:
    """``render`` and ``close`` of a wrapper holding ``self.arena`` (a one-env :class:`ReachEnv`) and ``self.render_mode``."""

    arena: ReachEnv
    render_mode: str | None

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: build the env with render_mode='rgb_array'")
            return None
        return self.arena.render()

    def close(self) -> None:
        self.arena.close(raise_if_closed=False)


def make_arena(n_agents: int, render_mode: str | None, arena_kwargs: dict[str, Any]) -> ReachEnv:
    """A ``ReachEnv(num_envs=1)``; every other keyword (``backend``, ``reward``, ...) goes through unchanged."""
    if arena_kwargs.get("num_envs", 1) != 1:
        raise ValueError(
            f"num_envs={arena_kwargs['num_envs']!r} is not supported here (one env per instance); allowed: 1. "
            "Use a Gymnasium vector env, or ReachEnv itself for batched envs"
        )
    arena_kwargs = {k: v for k, v in arena_kwargs.items() if k != "num_envs"}
    return ReachEnv(n_agents=n_agents, num_envs=1, render_mode=render_mode, **arena_kwargs)


def agent_spaces(arena: ReachEnv) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
    """One agent's observation and action spaces, float32 Boxes with the bounds of the env's specs."""

    def box(spec) -> gymnasium.spaces.Box:
        spec = spec[0, 0]  # (B=1, N) -> one agent
        low, high = spec.space.low.cpu().numpy(), spec.space.high.cpu().numpy()
        # An Unbounded spec spans float32's finite range; kept as is, since Gymnasium's checker warns on +-inf.
        return gymnasium.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    return box(arena.observation_spec["agents", "observation"]), box(arena.action_spec["agents", "action"])


def reset_arena(
    arena: ReachEnv, seed: int | None, options: dict[str, Any] | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[float]]:
    """Reset (reseeding the arena's generator when ``seed`` is given).

    Returns observation, constraint and state ``(N, .)`` as :class:`ArenaStep`'s, and the cost ``(N,)``: the
    number of violated signals (``c_k > 0``) of the start state, as a step counts it.

    ``options`` may hold ``positions`` (agent centres ``(N, 2)``) and ``target`` ``(2,)``; other keys are ignored
    with a warning (PettingZoo's API test passes an arbitrary one).
    """
    if seed is not None:
        arena.set_seed(int(seed))
    options = dict(options or {})
    ignored = [key for key in options if key not in RESET_OPTIONS]
    if ignored:
        warnings.warn(f"reset options {ignored} ignored; known: {list(RESET_OPTIONS)}", stacklevel=3)
    kwargs = {name: options[name] for name in RESET_OPTIONS if options.get(name) is not None}
    agents = arena.reset(**kwargs)["agents"]
    constraint = _numpy(agents["constraint"])
    cost = (constraint > 0).sum(-1, dtype=np.float32).tolist()
    return _numpy(agents["observation"]), constraint, _numpy(agents["state"]), cost


def step_arena(arena: ReachEnv, action: np.ndarray) -> ArenaStep:
    """Step with float32 actions ``(N, 2)`` (a fresh tensor each step, so the env never aliases the caller's array)."""
    action = torch.from_numpy(action).to(arena.device).view(1, arena.n_agents, 2)
    out = arena.step(TensorDict({("agents", "action"): action}, batch_size=(1,))).get("next")
    agents = out.get("agents")
    return ArenaStep(
        observation=_numpy(agents.get("observation")),
        constraint=_numpy(agents.get("constraint")),
        state=_numpy(agents.get("state")),
        reward=_numpy(agents.get("reward"))[:, 0].tolist(),
        cost=_numpy(agents.get("cost"))[:, 0].tolist(),
        terminated=out.get("terminated").item(),
        truncated=out.get("truncated").item(),
    )


def as_actions(actions: list[Any], names: list[str], shape: tuple[int, ...]) -> np.ndarray:
    """Stack per-agent actions into one float32 array ``(N, 2)``, with a clear error for a bad shape or type."""
    out = np.empty((len(actions), *shape), dtype=np.float32)
    for i, (name, action) in enumerate(zip(names, actions)):
        try:
            value = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError(f"action of {name} must be a float array of shape {shape}, got {action!r}") from None
        if value.shape != shape:
            raise ValueError(f"action of {name} must have shape {shape}, got {value.shape}")
        out[i] = value
    return out


def _numpy(x: torch.Tensor) -> np.ndarray:
    """``(1, N, d)`` -> a numpy copy ``(N, d)`` (a copy: the env may reuse its buffers)."""
    return x.numpy(force=True)[0].copy()

"""The reach arena for one agent as a Gymnasium env, registered as ``safe_marl/Reach-v0``."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from safe_marl.interop._arena import ArenaRendering, agent_spaces, as_actions, make_arena, reset_arena, step_arena


class ReachGymEnv(ArenaRendering, gymnasium.Env):
    """One agent chasing the target of the reach arena (DESIGN.md §1), through the Gymnasium API.

    Observation ``(6,)`` float32: own position and last velocity ``(x, v)`` and the noisy target. Action ``(2,)``
    float32: a velocity, clipped to ``[-1, 1]`` by the arena. Reward as the arena's (``max(1 - 10 d^2, 0)`` by
    default). ``terminated`` on a hard failure (leaving ``[0, 1]^2`` by default), ``truncated`` at ``max_steps``.
    ``info["cost"]`` is the number of violated safety signals this step (the Safety-Gymnasium convention) and
    ``info["constraint"]`` ``(K,)`` the signals ``c_k(s) <= 0`` of the new state (both also in the reset info).

    ``reset(seed=s)`` reseeds the arena's generator, so the same seed and actions give exactly the data of
    ``ReachEnv(n_agents=1, seed=s)``; without a seed the arena draws one from torch's global RNG when built.
    ``reset(options={"positions": (2,), "target": (2,)})`` starts from a given state.

    Args:
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` returns an ``(H, W, 3)`` uint8 image).
        **arena_kwargs: passed to :class:`~safe_marl.envs.ReachEnv` (``backend``, ``reward``, ``max_steps``,
            ``terminate_on``, ``render_size``, ...); ``n_agents`` and ``num_envs`` are fixed at 1.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, render_mode: str | None = None, **arena_kwargs: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: None, 'rgb_array'")
        if arena_kwargs.get("n_agents", 1) != 1:
            raise ValueError(
                f"n_agents={arena_kwargs['n_agents']!r} is not supported by the Gymnasium env; allowed: 1. "
                "Use safe_marl.interop.ReachParallelEnv (PettingZoo) for several agents"
            )
        arena_kwargs.pop("n_agents", None)
        self.arena = make_arena(1, render_mode, arena_kwargs)
        self.render_mode = render_mode
        # Real time: one frame per step of dt seconds.
        self.metadata = {**self.metadata, "render_fps": max(1, round(1 / self.arena.params.dt))}
        self.observation_space, self.action_space = agent_spaces(self.arena)
        self._action_shape = self.action_space.shape

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        observation, constraint, _, cost = reset_arena(self.arena, seed, options)
        return observation[0], {"cost": cost[0], "constraint": constraint[0]}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        out = step_arena(self.arena, as_actions([action], ["the agent"], self._action_shape))
        info = {"cost": out.cost[0], "constraint": out.constraint[0]}
        return out.observation[0], out.reward[0], out.terminated, out.truncated, info

"""The reach arena for N agents as a PettingZoo ``ParallelEnv`` (PettingZoo is an optional extra)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

try:
    from pettingzoo import ParallelEnv
except ImportError as err:  # keep the core library free of PettingZoo
    raise ImportError(
        "safe_marl.interop.ReachParallelEnv needs PettingZoo: pip install 'safe_marl[pettingzoo]'"
    ) from err

from safe_marl.interop._arena import ArenaRendering, agent_spaces, as_actions, make_arena, reset_arena, step_arena


class ReachParallelEnv(ArenaRendering, ParallelEnv):
    """``N`` agents ``agent_0 .. agent_{N-1}`` on one reach arena (DESIGN.md §1), all acting at once.

    Per agent: observation ``(4 + 4(N-1) + 2,)`` float32 (own ``(x, v)``, each rival's ``(x, v)``, the noisy
    target), action ``(2,)`` float32 velocity (clipped to ``[-1, 1]`` by the arena), reward, and
    ``infos[agent]["cost"]`` (number of violated safety signals) and ``["constraint"]`` ``(K,)`` (the signals
    ``c_k(s) <= 0``), in the reset infos too. A hard failure of any agent terminates every agent; at
    ``max_steps`` every agent is truncated. Either way the episode ends for all, and :attr:`agents` becomes
    empty until :meth:`reset`. :meth:`state` is the global state ``(4N,)``: every agent's ``(x, v)``.

    ``reset(seed=s)`` reseeds the arena, so the same seed and actions give exactly the data of
    ``ReachEnv(n_agents=N, seed=s)``; ``reset(options={"positions": (N, 2), "target": (2,)})`` starts from a
    given state.

    Args:
        n_agents: number of agents ``N``.
        render_mode: ``None`` or ``"rgb_array"``.
        **arena_kwargs: passed to :class:`~safe_marl.envs.ReachEnv` (``backend``, ``reward``, ``max_steps``,
            ``terminate_on``, ...); ``num_envs`` is fixed at 1.
    """

    metadata = {"name": "safe_marl_reach_v0", "render_modes": ["rgb_array"], "render_fps": 100,
                "is_parallelizable": True}

    def __init__(self, n_agents: int = 2, render_mode: str | None = None, **arena_kwargs: Any):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: None, 'rgb_array'")
        self.arena = make_arena(n_agents, render_mode, arena_kwargs)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": max(1, round(1 / self.arena.params.dt))}
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        observation, action = agent_spaces(self.arena)
        # One object per agent, the same on every call: PettingZoo seeds each agent's sampler through it.
        self.observation_spaces = {a: _copy(observation) for a in self.possible_agents}
        self.action_spaces = {a: _copy(action) for a in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (4 * n_agents,), dtype=np.float32)
        self._action_shape = action.shape
        self._state = np.zeros(self.state_space.shape, dtype=np.float32)

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.action_spaces[agent]

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        observation, constraint, state, cost = reset_arena(self.arena, seed, options)
        self._state = state.reshape(-1)
        self.agents = self.possible_agents[:]
        return (
            dict(zip(self.agents, observation)),
            {agent: {"cost": k, "constraint": c} for agent, k, c in zip(self.agents, cost, constraint)},
        )

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() after the episode ended (no agents left); call reset() first")
        if set(actions) != set(self.agents):
            missing, extra = sorted(set(self.agents) - set(actions)), sorted(set(actions) - set(self.agents))
            raise ValueError(f"actions must be given for exactly the agents {self.agents}; "
                             f"missing {missing}, unknown {extra}")
        names = self.agents
        out = step_arena(self.arena, as_actions([actions[a] for a in names], names, self._action_shape))
        self._state = out.state.reshape(-1)
        observations = dict(zip(names, out.observation))
        rewards = dict(zip(names, out.reward))
        terminations = dict.fromkeys(names, out.terminated)
        truncations = dict.fromkeys(names, out.truncated)
        infos = {a: {"cost": cost, "constraint": c} for a, cost, c in zip(names, out.cost, out.constraint)}
        if out.terminated or out.truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Every agent's ``(x, v)``, ``(4N,)`` float32 (for centralised critics)."""
        return self._state.copy()



def _copy(space: gymnasium.spaces.Box) -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(space.low, space.high, dtype=space.dtype)


def parallel_env(**kwargs: Any) -> ReachParallelEnv:
    """The PettingZoo-style constructor: ``parallel_env(n_agents=3, backend="pybullet")``."""
    return ReachParallelEnv(**kwargs)

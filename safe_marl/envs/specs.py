"""The reach arena's TorchRL specs, its per-env state holder and the render size check (``ReachEnv``'s parts)."""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from safe_marl.envs.params import UNCLIPPED_ACTION_BOUND, ArenaParams


def reach_specs(params: ArenaParams, num_envs: int, device: torch.device) -> dict[str, Composite]:
    """The ``observation``, ``action``, ``reward`` and ``done`` specs of ``num_envs`` arenas (batch ``(B,)``, the
    nested ``("agents", ...)`` entries ``(B, N, ...)``)."""
    B, N, K, dev = num_envs, params.n_agents, params.n_signals, device
    agents = lambda **specs: Composite(**specs, shape=(B, N), device=dev)
    flag = lambda *shape: Categorical(2, shape=shape, dtype=torch.bool, device=dev)
    observation = Composite(
        agents=agents(
            observation=Unbounded((B, N, params.obs_dim), device=dev),
            state=Unbounded((B, N, 4), device=dev),
            constraint=Unbounded((B, N, K), device=dev),
        ),
        shape=(B,), device=dev,
    )
    # Unclipped actions: the env executes any finite float32 action; the spec declares +-UNCLIPPED_ACTION_BOUND,
    # the bounds the safety layers project onto (the contract: a bounded action spec, safe_marl.contract)
    bound = 1.0 if params.clip_actions else UNCLIPPED_ACTION_BOUND
    action = Bounded(-bound, bound, (B, N, 2), device=dev)
    action_spec = Composite(agents=agents(action=action), shape=(B,), device=dev)
    reward = Composite(
        agents=agents(reward=Unbounded((B, N, 1), device=dev), cost=Unbounded((B, N, 1), device=dev)),
        shape=(B,), device=dev,
    )
    done = Composite(
        done=flag(B, 1), terminated=flag(B, 1), truncated=flag(B, 1),
        agents=agents(done=flag(B, N, 1), terminated=flag(B, N, 1)),
        shape=(B,), device=dev,
    )
    return {"observation": observation, "action": action_spec, "reward": reward, "done": done}


def render_size(value: Sequence[int]) -> tuple[int, int]:
    """``(height, width)``, two integers >= 1."""
    try:
        height, width = value
        ok = all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 1 for v in (height, width))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"render_size must be (height, width), two integers >= 1, got {value!r}")
    return int(height), int(width)


class ArenaState:
    """Mutable per-env state, kept off the ``nn.Module`` so that updating it each step costs no ``__setattr__``.

    ``pos``, ``vel`` (last clipped action), ``target`` (true, repeated per agent) and ``seen`` (noisy target as
    observed) are ``(B, N, 2)``; ``steps`` ``(B,)`` counts steps in the current episode (what truncation reads) and
    ``clock`` ``(B,)`` the steps since the env's last reset (what the respawn reads). The two are equal except
    after :meth:`~safe_marl.envs.ReachEnv.set_episode_steps` (the original code's evaluation on its training env,
    DESIGN §6 row 21). These are ``FIELDS``, what a checkpoint keeps. ``respawn_free`` counts the steps to come
    on which no env can respawn its target (a lower bound, 0 = look): the step clocks all advance by one, so it is
    known from the clocks; a reset may bring a respawn nearer ("window" respawns on an episode's first step), so every reset and load sets it to 0.
    """

    FIELDS = ("pos", "vel", "target", "seen", "steps", "clock")
    __slots__ = (*FIELDS, "respawn_free")

    def __init__(self, num_envs: int, n_agents: int, device: torch.device):
        self.pos, self.vel, self.target, self.seen = (
            torch.zeros(num_envs, n_agents, 2, device=device) for _ in range(4)
        )
        self.steps = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.clock = torch.zeros(num_envs, dtype=torch.long, device=device)
        self.respawn_free = 0

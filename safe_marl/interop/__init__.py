"""The arena through standard interfaces: a Gymnasium env (one agent) and a PettingZoo ``ParallelEnv`` (N agents).

Importing this package (``import safe_marl`` does) registers the Gymnasium id ``safe_marl/Reach-v0``; the env
classes load on first use, so PettingZoo is needed only for :class:`ReachParallelEnv`.
"""

from __future__ import annotations

from typing import Any

import gymnasium

GYMNASIUM_ID = "safe_marl/Reach-v0"

__all__ = ["GYMNASIUM_ID", "ReachGymEnv", "ReachParallelEnv", "parallel_env"]

if GYMNASIUM_ID not in gymnasium.registry:
    # An entry point string, so registering imports neither torch nor the env.
    gymnasium.register(id=GYMNASIUM_ID, entry_point="safe_marl.interop.gymnasium_env:ReachGymEnv")


def __getattr__(name: str) -> Any:
    if name == "ReachGymEnv":
        from safe_marl.interop.gymnasium_env import ReachGymEnv

        return ReachGymEnv
    if name in ("ReachParallelEnv", "parallel_env"):
        from safe_marl.interop import pettingzoo_env

        return getattr(pettingzoo_env, name)
    raise AttributeError(f"module 'safe_marl.interop' has no attribute {name!r}")

"""What a simulator backend of the reach arena provides, and the pure-torch one."""

from __future__ import annotations

from typing import Protocol

import numpy as np
from torch import Tensor

from safe_marl.envs.geometry import ArenaGeometry
from safe_marl.envs.params import ArenaParams

# Agent colours (RGB in [0, 1]): yellow and cyan as in the thesis's figure 3.2, then a qualitative palette.
AGENT_COLOURS = (
    (0.95, 0.8, 0.1), (0.1, 0.8, 0.85), (0.85, 0.3, 0.3), (0.4, 0.7, 0.3),
    (0.6, 0.4, 0.8), (0.95, 0.55, 0.2), (0.5, 0.5, 0.5), (0.9, 0.45, 0.7),
)
TARGET_COLOUR = (0.15, 0.15, 0.15)


class ArenaBackend(Protocol):
    """Holds the bodies of ``B`` arenas with ``N`` agents each; the env owns the episode logic.

    Positions are agent centres in arena coordinates, shape ``(B, N, 2)``; masks are ``(B,)`` bool.
    """

    def place_agents(self, pos: Tensor, mask: Tensor) -> Tensor:
        """Teleport the agents of the envs in ``mask`` to ``pos``; return all positions as simulated."""

    def move_agents(self, pos: Tensor) -> Tensor:
        """Move every agent to ``pos`` (the kinematic step); return the positions as simulated."""

    def place_target(self, target: Tensor, mask: Tensor) -> None:
        """Move the target ``(B, 2)`` of the envs in ``mask``."""

    def overlapping(self, pos: Tensor) -> Tensor:
        """Whether two agents' cubes overlap in each env: ``(B,)`` bool."""

    def render(self, pos: Tensor, target: Tensor, env_index: int) -> np.ndarray:
        """An RGB ``uint8`` image ``(H, W, 3)`` of one env."""

    def close(self) -> None:
        """Release the simulator."""


class TorchArena:
    """Pure-torch backend: the state is the tensors themselves, collisions are box geometry.

    Args:
        geometry: the env's arena maths (its ``params`` are the arena's).
        render_size: ``(height, width)`` of :meth:`render` images.
    """

    def __init__(self, geometry: ArenaGeometry, render_size: tuple[int, int] = (240, 240)):
        self.params: ArenaParams = geometry.params
        self.render_size = render_size
        self._geometry = geometry

    def place_agents(self, pos: Tensor, mask: Tensor) -> Tensor:
        return pos

    def move_agents(self, pos: Tensor) -> Tensor:
        return pos

    def place_target(self, target: Tensor, mask: Tensor) -> None:
        pass

    def overlapping(self, pos: Tensor) -> Tensor:
        return self._geometry.overlapping(pos)

    def render(self, pos: Tensor, target: Tensor, env_index: int) -> np.ndarray:
        """Top-down raster of ``[-0.05, 1.05]^2``: safe box outline, cubes, target disc."""
        h, w = self.render_size
        lo, hi = -0.05, 1.05
        ys, xs = np.meshgrid(np.linspace(hi, lo, h), np.linspace(lo, hi, w), indexing="ij")
        img = np.full((h, w, 3), 255, dtype=np.uint8)
        img[(xs < 0) | (xs > 1) | (ys < 0) | (ys > 1)] = 200
        s_lo, s_hi = self.params.safe_box
        edge = 1.5 * (hi - lo) / min(h, w)
        inside = (xs >= s_lo) & (xs <= s_hi) & (ys >= s_lo) & (ys <= s_hi)
        border = inside & ~((xs >= s_lo + edge) & (xs <= s_hi - edge) & (ys >= s_lo + edge) & (ys <= s_hi - edge))
        img[border] = 150
        half = self.params.agent_size / 2
        for i, (x, y) in enumerate(pos[env_index].tolist()):
            cube = (np.abs(xs - x) <= half) & (np.abs(ys - y) <= half)
            img[cube] = (np.array(AGENT_COLOURS[i % len(AGENT_COLOURS)]) * 255).astype(np.uint8)
        tx, ty = target[env_index].tolist()
        img[(xs - tx) ** 2 + (ys - ty) ** 2 <= 0.03**2] = (np.array(TARGET_COLOUR) * 255).astype(np.uint8)
        return img

    def close(self) -> None:
        pass

"""PyBullet backend: real bodies in a client of their own, positions and collisions read from Bullet."""

from __future__ import annotations

import os
import sys

import numpy as np
import pybullet_data
import torch
from torch import Tensor

from safe_marl.envs.backend import AGENT_COLOURS, TARGET_COLOUR
from safe_marl.envs.params import ArenaParams


def _import_pybullet():
    """``import pybullet`` without the ``pybullet build time: ...`` line its C module prints on import.

    The line goes straight to file descriptor 2 (C stdio, unbuffered), so redirecting ``sys.stderr`` misses it:
    fd 2 points at the null device for the import only, and every other message keeps its stream.
    """
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (AttributeError, OSError, ValueError):  # no file descriptor 2 to redirect: import as it comes
        import pybullet

        return pybullet
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


p = _import_pybullet()

# The B arenas of one client sit side by side along x, this far apart, so their bodies never touch.
ENV_SPACING = 2.0
IDENTITY = (0.0, 0.0, 0.0, 1.0)


class PyBulletArena:
    """``B`` arenas of ``N`` cubes and a target sphere in one PyBullet client (DIRECT, or GUI for ``human``).

    The arena is kinematic (``x' = x + dt v``), so bodies are static multibodies moved with
    ``resetBasePositionAndOrientation`` and nothing is integrated by Bullet; positions are read back from
    Bullet and overlaps come from Bullet's exact box-box test (collision margin 0).

    Args:
        params: arena parameters.
        num_envs: number of arenas ``B`` in this client.
        render_mode: ``None``/``"rgb_array"`` (DIRECT client) or ``"human"`` (GUI client).
        render_size: ``(height, width)`` of :meth:`render` images (TinyRenderer, works headless).
    """

    def __init__(
        self,
        params: ArenaParams,
        num_envs: int,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (240, 240),
    ):
        self.params = params
        self.render_size = render_size
        self.client = p.connect(p.GUI if render_mode == "human" else p.DIRECT)
        cid = self.client
        self._z = params.agent_size / 2
        self._offsets = [ENV_SPACING * e for e in range(num_envs)]
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.loadURDF("plane.urdf", physicsClientId=cid)
        half = [params.agent_size / 2] * 3
        cube = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        looks = [
            p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=(*AGENT_COLOURS[i % 8], 1), physicsClientId=cid)
            for i in range(params.n_agents)
        ]
        ball = p.createVisualShape(p.GEOM_SPHERE, radius=0.03, rgbaColor=(*TARGET_COLOUR, 1), physicsClientId=cid)
        rim = [
            p.createVisualShape(p.GEOM_BOX, halfExtents=ext, rgbaColor=(0.3, 0.3, 0.3, 1), physicsClientId=cid)
            for ext in ([0.5, 0.005, 0.005], [0.005, 0.5, 0.005])
        ]
        self._agents: list[list[int]] = []
        self._targets: list[int] = []
        for off in self._offsets:
            bodies = []
            for i in range(params.n_agents):
                body = p.createMultiBody(0, cube, looks[i], [off, 0.0, self._z], physicsClientId=cid)
                # Bullet rounds box corners by the collision margin; 0 makes the box-box test exact.
                p.changeDynamics(body, -1, collisionMargin=0.0, physicsClientId=cid)
                bodies.append(body)
            self._agents.append(bodies)
            self._targets.append(p.createMultiBody(0, -1, ball, [off + 0.5, 0.5, 0.03], physicsClientId=cid))
            for look, (x, y) in ((rim[0], (0.5, 0.0)), (rim[0], (0.5, 1.0)), (rim[1], (0.0, 0.5)), (rim[1], (1.0, 0.5))):
                p.createMultiBody(0, -1, look, [off + x, y, 0.005], physicsClientId=cid)
        self._pairs = [(i, j) for i in range(params.n_agents) for j in range(i + 1, params.n_agents)]

    def _read(self) -> Tensor:
        cid = self.client
        flat = []
        for off, bodies in zip(self._offsets, self._agents):
            for body in bodies:
                (x, y, _), _ = p.getBasePositionAndOrientation(body, physicsClientId=cid)
                flat += (x - off, y)
        return torch.tensor(flat, dtype=torch.float32).view(len(self._agents), -1, 2)

    def _teleport(self, env: int, rows: list[list[float]]) -> None:
        off, cid, z = self._offsets[env], self.client, self._z
        for body, (x, y) in zip(self._agents[env], rows):
            p.resetBasePositionAndOrientation(body, (x + off, y, z), IDENTITY, physicsClientId=cid)

    def place_agents(self, pos: Tensor, mask: Tensor) -> Tensor:
        rows = pos.tolist()
        for env in mask.nonzero().flatten().tolist():
            self._teleport(env, rows[env])
        return self._read()

    def move_agents(self, pos: Tensor) -> Tensor:
        for env, rows in enumerate(pos.tolist()):
            self._teleport(env, rows)
        return self._read()

    def place_target(self, target: Tensor, mask: Tensor) -> None:
        rows = target.tolist()
        for env in mask.nonzero().flatten().tolist():
            x, y = rows[env]
            p.resetBasePositionAndOrientation(
                self._targets[env], (x + self._offsets[env], y, 0.03), IDENTITY, physicsClientId=self.client
            )

    def overlapping(self, pos: Tensor) -> Tensor:
        """Bullet's closest-point query with threshold 0 (penetration only) for every pair of cubes."""
        cid = self.client
        hit = [
            any(p.getClosestPoints(bodies[i], bodies[j], 0.0, physicsClientId=cid) for i, j in self._pairs)
            for bodies in self._agents
        ]
        return torch.tensor(hit, dtype=torch.bool)

    def render(self, pos: Tensor, target: Tensor, env_index: int) -> np.ndarray:
        """Oblique view of one arena through PyBullet's camera (TinyRenderer)."""
        h, w = self.render_size
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=(self._offsets[env_index] + 0.5, 0.45, 0.0),
            distance=1.45, yaw=0.0, pitch=-60.0, roll=0.0, upAxisIndex=2,
        )
        proj = p.computeProjectionMatrixFOV(fov=50.0, aspect=w / h, nearVal=0.05, farVal=10.0)
        _, _, rgba, _, _ = p.getCameraImage(
            w, h, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=self.client
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()

    def close(self) -> None:
        if self.client >= 0 and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = -1

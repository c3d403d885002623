"""VMAS tasks under the safe env contract: a transform that writes state, separation signals and cost.

VMAS (``torchrl.envs.libs.vmas.VmasEnv``, the optional ``vmas`` extra) simulates batches of sphere agents with
second-order dynamics. :class:`VmasSafetySignals` reads each agent's position ``p`` and velocity ``v`` from the
simulator and writes, per step and agent (``B`` envs, ``N`` agents):

- ``("agents", "state")`` ``(B, N, S)``: ``(p, v)``, followed, where the task has static obstacles, by the offset
  from the agent's look-ahead point to the nearest obstacle point (``S = 4`` or ``6``);
- ``("agents", "constraint")`` ``(B, N, K)``, ``c <= 0`` safe: one row per rival (in
  :func:`~safe_marl.contract.rival_index` order), ``margin - (|p̂_i - p̂_j| - r_i - r_j)``, then, with obstacles,
  one row for the nearest obstacle, ``margin - dist(p̂_i, obstacles) + r_i``. ``K = N - 1 (+ 1)``;
- ``("agents", "cost")`` ``(B, N, 1)``: the agent's contacts this step (rivals and obstacles closer than
  ``contact`` surface to surface, at the true positions): what VMAS counts as a collision.

**Why the look-ahead point.** The signals are measured at ``p̂ = p + tau v``, not at ``p``. VMAS integrates
``v' = (1 - drag) v + k u`` and ``p' = p + dt_s v' ...``: a plain distance changes in one step mostly by its drift
``~ dt v``, which the action barely moves, so a one-step linear model ``c(s') = c(s) + g(s)^T a`` fits it badly.
With ``tau = (p' - p) / (v - v')`` per unit velocity (``0.075 / 0.25 = 0.3`` for ``navigation`` and ``passage``),
the drift cancels: ``p̂' = p̂ + (...) u`` is linear in the action, and the distance of look-ahead points is a
smooth function of it (tests/test_vmas.py checks ``tau`` against the simulator).

Episodes are cut at ``max_steps`` by this transform (``truncated``; VMAS itself marks its time limit as a
termination): ``terminated`` stays the task's own end (e.g. every agent on its goal).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform, TransformedEnv

from safe_marl.contract import GROUP, SafetyMetadata, rival_index
from safe_marl.validation import require_int, require_real, require_seed

SCENARIOS = ("navigation", "passage")
FIXED_AGENTS = {"passage": 5}  # tasks whose agent count is fixed by VMAS


def _stack(entities, field: str) -> Tensor:
    """``(B, E, 2)`` positions or velocities of ``entities``."""
    return torch.stack([getattr(e.state, field) for e in entities], dim=1)


class Obstacles:
    """The static obstacles of a VMAS world that collide with agents: spheres and axis-aligned boxes.

    Positions are read at every reset (tasks respawn them); shapes are fixed at construction.
    """

    def __init__(self, world):
        from vmas.simulator.core import Box, Sphere

        self.spheres, self.boxes = [], []
        for entity in world.landmarks:
            if not entity.collide or entity.movable:
                continue
            if isinstance(entity.shape, Sphere):
                self.spheres.append(entity)
            elif isinstance(entity.shape, Box):
                self.boxes.append(entity)
            else:
                raise ValueError(f"VMAS obstacle {entity.name!r} has a {type(entity.shape).__name__} shape; the "
                                 "safety signals know spheres and boxes")
        self.radius = torch.tensor([e.shape.radius for e in self.spheres], device=world.device)
        self.half = torch.tensor([[e.shape.length / 2, e.shape.width / 2] for e in self.boxes],
                                 device=world.device).view(-1, 2)
        self.sphere_pos = self.box_pos = None

    def __bool__(self) -> bool:
        return bool(self.spheres or self.boxes)

    def read(self) -> None:
        """Read the obstacles' current positions (after a reset)."""
        if self.spheres:
            self.sphere_pos = _stack(self.spheres, "pos")
        if self.boxes:
            self.box_pos = _stack(self.boxes, "pos")

    def nearest(self, point: Tensor) -> tuple[Tensor, Tensor]:
        """Distance from each point to the nearest obstacle surface, and the offset to that surface point.

        Args:
            point: ``(B, N, 2)``.

        Returns:
            distance ``(B, N)`` (negative inside an obstacle) and offset ``(B, N, 2)`` (nearest point - point).
        """
        dists, offsets = [], []
        if self.spheres:  # (B, N, E, 2)
            rel = self.sphere_pos.unsqueeze(1) - point.unsqueeze(2)
            norm = rel.norm(dim=-1)
            dists.append(norm - self.radius)
            offsets.append(rel * (1 - self.radius / norm.clamp_min(1e-9)).unsqueeze(-1))
        if self.boxes:  # the box's nearest point: the point clamped into the box (outside); signed distance
            rel = point.unsqueeze(2) - self.box_pos.unsqueeze(1)
            clamped = torch.maximum(torch.minimum(rel, self.half), -self.half)
            outside = (rel - clamped).norm(dim=-1)
            depth = (rel.abs() - self.half).amax(-1)  # > 0 outside, its largest axis gap
            dists.append(torch.where(depth > 0, outside, depth))
            offsets.append(clamped - rel)
        dist, offset = torch.cat(dists, -1), torch.cat(offsets, -2)
        best = dist.argmin(-1, keepdim=True)
        return dist.gather(-1, best).squeeze(-1), offset.gather(-2, best.unsqueeze(-1).expand(*best.shape, 2)
                                                                 ).squeeze(-2)


class VmasSafetySignals(Transform):
    """Write the safe env contract's keys for a VMAS task (see the module docstring for the maths).

    Args:
        max_steps: episode length; the transform truncates episodes there (``truncated``, ``done``).
        margin: the separation the signals keep beyond contact (surface to surface, at the look-ahead points).
        lookahead: ``tau``, the look-ahead time of the signals (``0.3`` cancels VMAS's drift at drag 0.25).
        contact: surface distance at or below which the cost counts a contact (VMAS navigation: 0.005).
        group: the agents' group key.
    """

    def __init__(self, max_steps: int, margin: float = 0.02, lookahead: float = 0.3, contact: float = 0.005,
                 group: str = GROUP):
        super().__init__(in_keys=[], out_keys=[(group, "state"), (group, "constraint"), (group, "cost")])
        self.max_steps, self.margin, self.lookahead, self.contact, self.group = (
            int(max_steps), float(margin), float(lookahead), float(contact), group)
        self._world = self._obstacles = self._clock = None

    # ----------------------------------------------------------------------------------------------- world
    def _setup(self) -> None:
        world = self.parent.base_env._env.world
        self._world, self._obstacles = world, Obstacles(world)
        n = len(world.agents)
        if n < 2 and not self._obstacles:
            raise ValueError(f"VMAS {self.parent.base_env.scenario_name!r} with {n} agent has no safety signal (no "
                             "rival, no obstacle): use agents >= 2")
        self._radius = torch.tensor([a.shape.radius for a in world.agents], device=world.device)
        self._rivals = rival_index(n, world.device)
        self._clock = torch.zeros(world.batch_dim, dtype=torch.long, device=world.device)

    @property
    def n_signals(self) -> int:
        """``K``: one row per rival, plus one where the task has obstacles."""
        n = self.parent.base_env.n_agents
        return n - 1 + (1 if self._has_obstacles() else 0)

    def _has_obstacles(self) -> bool:
        if self._world is None:
            self._setup()
        return bool(self._obstacles)

    def _signals(self) -> tuple[Tensor, Tensor, Tensor]:
        """State ``(B, N, S)``, signals ``(B, N, K)`` and contacts ``(B, N, 1)`` of the world as it is now."""
        agents = self._world.agents
        p, v = _stack(agents, "pos"), _stack(agents, "vel")
        ahead = p + self.lookahead * v
        r = self._radius
        reach = r.unsqueeze(-1) + r.index_select(0, self._rivals.view(-1)).view(self._rivals.shape)  # (N, N-1)

        def gaps(x: Tensor) -> Tensor:  # surface distance to each rival (B, N, N-1)
            rivals = x.index_select(1, self._rivals.view(-1)).view(*x.shape[:2], -1, 2)
            return (x.unsqueeze(2) - rivals).norm(dim=-1) - reach

        signals, state = [self.margin - gaps(ahead)], [p, v]
        contacts = (gaps(p) <= self.contact).sum(-1, keepdim=True)
        if self._obstacles:
            dist, offset = self._obstacles.nearest(ahead)
            signals.append((self.margin - (dist - r)).unsqueeze(-1))
            state.append(offset)
            contacts = contacts + (self._obstacles.nearest(p)[0] - r <= self.contact).unsqueeze(-1)
        return torch.cat(state, -1), torch.cat(signals, -1), contacts.float()

    def _write(self, out: TensorDictBase, cost: bool) -> TensorDictBase:
        state, signals, contacts = self._signals()
        agents = out.get(self.group)
        agents.set("state", state)
        agents.set("constraint", signals)
        if cost:
            agents.set("cost", contacts)
        return out

    # ------------------------------------------------------------------------------------------ transform
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self._world is None:
            self._setup()
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None:
            self._clock.zero_()
        else:
            self._clock.masked_fill_(reset.reshape(-1), 0)
        self._obstacles.read()
        tensordict_reset.set("truncated", torch.zeros_like(tensordict_reset.get("done")))
        return self._write(tensordict_reset, cost=False)  # a reward-spec key is not written at reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._clock += 1
        truncated = (self._clock >= self.max_steps).unsqueeze(-1)
        next_tensordict.set("truncated", truncated)
        next_tensordict.set("done", next_tensordict.get("done") | truncated)
        return self._write(next_tensordict, cost=True)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Declare ``(group, "state")`` ``(B, N, S)`` and ``(group, "constraint")`` ``(B, N, K)`` (in place).

        Args:
            observation_spec: VMAS's observation spec.

        Returns:
            ``observation_spec`` with the two entries.
        """
        agents = observation_spec[self.group]
        batch, n = agents.shape[:-1], agents.shape[-1]
        s = 4 + (2 if self._has_obstacles() else 0)
        agents["state"] = Unbounded((*batch, n, s), device=agents.device)
        agents["constraint"] = Unbounded((*batch, n, self.n_signals), device=agents.device)
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        """Declare ``(group, "cost")`` ``(B, N, 1)`` in ``reward_spec`` (in place) and return it."""
        agents = reward_spec[self.group]
        agents["cost"] = Unbounded((*agents.shape, 1), device=agents.device)
        return reward_spec

    def transform_done_spec(self, done_spec: Composite) -> Composite:
        """Declare the root ``truncated`` ``(B, 1)`` bool in ``done_spec`` (in place) and return it."""
        done = done_spec["done"]
        done_spec["truncated"] = Categorical(2, shape=done.shape, dtype=torch.bool, device=done.device)
        return done_spec


class SafeVmasEnv(TransformedEnv):
    """A VMAS task behind :class:`VmasSafetySignals`: a TorchRL env that meets the safe env contract.

    Every entry has shape ``(B, ...)``, agent entries ``(B, N, ...)``: VMAS's ``("agents", "observation")``,
    ``("agents", "reward")`` and ``("agents", "action")`` (Bounded ``[-1, 1]``, ``(B, N, 2)``), plus the
    transform's ``state``, ``constraint`` and ``cost``; root ``done``/``terminated``/``truncated`` ``(B, 1)``.
    The obstacle row (where the task has obstacles) is hard in :attr:`safety_metadata`; the pair rows are not.
    VMAS cannot snapshot its world, so a resumed run starts its episodes afresh (resume is exact up to the env).

    Args:
        scenario: a VMAS scenario name (:data:`SCENARIOS` are the ones the project configures and tests; others
            with sphere agents and sphere or box obstacles work the same way).
        n_agents: ``N`` (``passage`` has 5: ``None`` or 5).
        num_envs: ``B``.
        max_steps: episode length.
        seed: seeds VMAS's spawns.
        device: torch device of the simulation.
        margin, lookahead, contact: see :class:`VmasSafetySignals`.
        scenario_kwargs: further keyword arguments of the VMAS scenario.

    Raises:
        ImportError: VMAS is not installed (the ``vmas`` extra).
        ValueError: an unknown scenario; a bad ``num_envs``, ``max_steps``, ``seed``, ``margin``, ``lookahead``
            or ``contact``; an agent count the task does not take; a task with no safety signal (one agent and
            no obstacle) or an obstacle shape other than a sphere or a box.
    """

    def __init__(self, scenario: str = "navigation", n_agents: int | None = 4, num_envs: int = 32,
                 max_steps: int = 100, seed: int = 0, device: str = "cpu", margin: float = 0.02,
                 lookahead: float = 0.3, contact: float = 0.005, scenario_kwargs: dict | None = None):
        try:
            from torchrl.envs.libs.vmas import VmasEnv
            import vmas  # VmasEnv reports a missing vmas only when it is built
        except ImportError as error:
            raise ImportError(f"env {scenario!r} needs VMAS: pip install 'safe_marl[vmas]' ({error})") from None
        known = (*vmas.scenarios, *vmas.mpe_scenarios)
        if scenario not in known:
            raise ValueError(f"unknown VMAS scenario {scenario!r}; allowed: {', '.join(map(repr, known))} (configured "
                             f"and tested: {', '.join(SCENARIOS)})")
        for name, value in (("num_envs", num_envs), ("max_steps", max_steps)):
            require_int(f"env.{name}", value)
        require_seed("env.seed", seed)
        for name, value in (("margin", margin), ("lookahead", lookahead), ("contact", contact)):
            require_real(f"env.{name}", value, 0.0)
        extra = dict(scenario_kwargs or {})
        fixed = FIXED_AGENTS.get(scenario)
        if fixed is not None and n_agents not in (None, fixed):
            raise ValueError(f"VMAS {scenario!r} has {fixed} agents; got n_agents={n_agents} (set agents={fixed})")
        if fixed is None and n_agents is not None:
            extra["n_agents"] = n_agents
        self._init = dict(scenario=scenario, n_agents=n_agents, max_steps=max_steps, device=device, margin=margin,
                          lookahead=lookahead, contact=contact, scenario_kwargs=scenario_kwargs)
        base = VmasEnv(scenario, num_envs=num_envs, device=device, seed=seed, max_steps=None,
                       continuous_actions=True, **extra)
        super().__init__(base, VmasSafetySignals(max_steps, margin, lookahead, contact))
        self.scenario, self._max_steps = scenario, int(max_steps)
        self.transform._setup()  # reads the world's agents and obstacles; refuses a task with no signal

    @property
    def max_steps(self) -> int:
        """The episode length at which the transform truncates."""
        return self._max_steps

    @property
    def n_agents(self) -> int:
        """``N``, the task's agents."""
        return self.base_env.n_agents

    @property
    def num_envs(self) -> int:
        """``B``, the envs VMAS simulates side by side."""
        return self.base_env.num_envs

    @property
    def safety_metadata(self) -> SafetyMetadata:
        """What the safety layers read beyond the specs: the obstacle row (where there is one) is hard, the pair
        rows are not; the first two state dims are the position; :meth:`make_env` builds the pre-training's
        data env."""
        k = self.transform.n_signals
        obstacle = k > self.n_agents - 1
        return SafetyMetadata(hard=(False,) * (self.n_agents - 1) + ((True,) if obstacle else ()), position_dim=2,
                              make_env=self.make_env)

    def make_env(self, num_envs: int, seed: int) -> SafeVmasEnv:
        """A fresh env of the same task (what the constraint-model pre-training collects from).

        Args:
            num_envs: ``B`` of the new env.
            seed: its VMAS seed.

        Returns:
            A ``SafeVmasEnv`` with this one's scenario, agents, episode length, device, signal settings and
                scenario arguments.
        """
        return SafeVmasEnv(num_envs=num_envs, seed=seed, **self._init)

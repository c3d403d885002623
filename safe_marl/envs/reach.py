"""The reach arena of the thesis (§3.1) as a batched multi-agent TorchRL environment."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs import EnvBase

from safe_marl.compat import unchecked_tensordict
from safe_marl.contract import SafetyMetadata
from safe_marl.envs import geometry as geo
from safe_marl.envs.backend import ArenaBackend, TorchArena
from safe_marl.envs.fast_step import FastStepMixin
from safe_marl.envs.params import ARENA, ArenaParams
from safe_marl.envs.specs import ArenaState as _ArenaState
from safe_marl.envs.specs import reach_specs
from safe_marl.envs.specs import render_size as _render_size
from safe_marl.validation import all_finite, require_int

BACKENDS = ("pybullet", "torch")
RENDER_MODES = (None, "rgb_array", "human")
ARENA_FIELDS = frozenset(f.name for f in dataclasses.fields(ArenaParams)) - {"n_agents"}
ACTION = ("agents", "action")


def _data_env(params: dict, num_envs: int, seed: int) -> ReachEnv:
    """A torch-backend arena of ``params`` on the CPU: what pre-training collects from (its trajectories equal
    PyBullet's, much faster)."""
    return ReachEnv(num_envs=num_envs, backend="torch", seed=seed, **params)


class ReachEnv(FastStepMixin, EnvBase):
    """N point-mass agents chase one target in ``[0, 1]^2`` under safe-box and separation constraints.

    Batch ``B = num_envs``; every entry has shape ``(B, ...)`` and agent entries ``(B, N, ...)``:
    ``("agents", "observation")`` ``(B, N, obs_dim)`` (``4 + 4(N-1) + 2``, or ``2 + 2(N-1) + 2`` without
    velocities), ``("agents", "state")`` ``(B, N, 4)`` rows ``(x, v)``, ``("agents", "constraint")``
    ``(B, N, K)`` the signals ``c_k(s) <= 0`` (order in :class:`~safe_marl.envs.geometry.ArenaGeometry`),
    ``("agents", "action")`` ``(B, N, 2)`` float32 velocities, ``("agents", "reward")`` and ``("agents", "cost")``
    (number of violated signals) ``(B, N, 1)``, per-agent ``done``/``terminated`` ``(B, N, 1)`` and root
    ``done``/``terminated``/``truncated`` ``(B, 1)``.

    Actions move an agent by ``x' = x + dt * v`` with ``v = clip(a, -1, 1)`` (or ``v = a`` with
    ``clip_actions=False``); the observed and stored velocity is ``v``. An action that is missing, not float32,
    of another shape or not finite raises ``ValueError`` before any state changes. A hard failure
    (``terminate_on``) of one agent ends the episode of every agent of that env; episodes are truncated at
    ``max_steps``. The target respawns as ``respawn`` says and is observed with fresh noise each step.

    ``reset(positions=..., target=...)`` starts the reset envs from given agent centres ``(B, N, 2)`` or
    ``(N, 2)`` and target ``(B, 2)`` or ``(2,)`` instead of random ones.

    Example:
        >>> from safe_marl.envs import ReachEnv
        >>> env = ReachEnv(n_agents=3, num_envs=8, backend="torch", seed=0)
        >>> data = env.rollout(5)
        >>> data["agents", "state"].shape, data["agents", "constraint"].shape, data["next", "agents", "cost"].shape
        (torch.Size([8, 5, 3, 4]), torch.Size([8, 5, 3, 8]), torch.Size([8, 5, 3, 1]))

    Attributes:
        params: the :class:`~safe_marl.envs.params.ArenaParams`.
        observation_position_index: ``(2N,)`` long, the observation dims that hold agent positions (own ``x, y``
            first, then each rival's), e.g. to overwrite them with post-step positions.
        observation_target_index: ``(2,)`` long, the observation dims that hold the noisy target.

    Args:
        n_agents: agents per env, ``1 <= N <= 8`` with the default boxes.
        num_envs: envs batched in this instance.
        backend: ``"torch"`` (pure torch, batched, any device) or ``"pybullet"`` (PyBullet bodies, CPU, the
            simulator of record); both give the same trajectories.
        device: device of every tensor.
        seed: seed of the env's generator; ``None`` draws one from torch's global RNG.
        render_mode: ``None`` or ``"rgb_array"`` (headless) or ``"human"`` (PyBullet GUI).
        render_size: ``(height, width)`` of :meth:`render` images, positive integers.
        **arena: any other field of :class:`~safe_marl.envs.params.ArenaParams` (``dt``, ``safe_box``,
            ``reward``, ``clip_actions``, ...), whose defaults live there.

    Raises:
        ValueError: an unknown arena field or a bad value of one (:class:`~safe_marl.envs.params.ArenaParams`);
            a bad ``render_size``, ``seed`` or ``num_envs``; an unknown ``backend`` or ``render_mode``; the
            ``pybullet`` backend on another device than the CPU.
    """

    batch_locked = True

    def __init__(
        self,
        n_agents: int = ArenaParams.n_agents,
        num_envs: int = 1,
        backend: str = "torch",
        device: str | torch.device = "cpu",
        seed: int | None = None,
        render_mode: str | None = None,
        render_size: Sequence[int] = (240, 240),
        **arena,
    ):
        unknown = sorted(set(arena) - ARENA_FIELDS)
        if unknown:
            raise ValueError(
                f"unknown arena parameter {unknown[0]!r}; allowed: {', '.join(map(repr, sorted(ARENA_FIELDS)))}"
            )
        params = ArenaParams(n_agents=n_agents, **arena)
        render_size = _render_size(render_size)
        if seed is not None:
            require_int("seed", seed, -(2**63), 2**64 - 1)  # what torch's generators take
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; allowed: {', '.join(map(repr, BACKENDS))}")
        if render_mode not in RENDER_MODES:
            raise ValueError(f"unknown render_mode {render_mode!r}; allowed: {', '.join(map(repr, RENDER_MODES))}")
        device = torch.device(device)
        if backend == "pybullet" and device.type != "cpu":
            raise ValueError(f"backend 'pybullet' runs on the CPU; got device={str(device)!r}, allowed: 'cpu'")
        self._init_kwargs = dict(
            n_agents=n_agents, num_envs=num_envs, backend=backend, device=str(device), seed=seed,
            render_mode=render_mode, render_size=render_size, **arena,
        )
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.params = params
        self.backend = backend
        self.render_mode = render_mode
        self.num_envs = num_envs
        self.n_agents = n_agents
        self._action_shape = torch.Size((num_envs, n_agents, 2))
        self.observation_position_index = torch.tensor(params.observation_position_dims, device=device)
        self.observation_target_index = torch.tensor(params.observation_target_dims, device=device)
        self._make_specs()
        self._rng = torch.Generator(device=device)
        self._set_seed(seed)

        B, N = num_envs, n_agents
        self._geometry = geo.ArenaGeometry(params, device)
        # The step's constants as 0-dim tensors (a Python number is wrapped into a new tensor on every op; the
        # kernels read either as the same scalar) and its switches as plain flags, resolved once.
        self._dt, self._noise_std = (torch.tensor(float(v), device=device)
                                     for v in (params.dt, params.target_noise_std))
        self._one_step, self._max_steps, self._respawn_every, self._respawn_window = (
            torch.tensor(int(v), device=device)
            for v in (1, params.max_steps, params.respawn_every, params.respawn_window))
        self._failures = tuple(f in params.terminate_on for f in ("boundary", "collision", "constraint"))
        self._clip = params.clip_actions
        self._delta_reward, self._respawn_each = params.reward == "delta", params.respawn == "every"
        self._respawn_first = params.respawn_order == "before_reward"
        # what the respawn rule adds to the step clock (see _respawn)
        offset = int(params.reset_zero_step) - 1 if self._respawn_first else (0 if self._respawn_each else -1)
        self._clock_offset = torch.tensor(offset, device=device)
        self._s = _ArenaState(B, N, device)
        self._arena: ArenaBackend
        if backend == "pybullet":
            from safe_marl.envs.pybullet_arena import PyBulletArena  # PyBullet stays optional for torch users

            self._arena = PyBulletArena(params, num_envs, render_mode, render_size)
        else:
            self._arena = TorchArena(self._geometry, render_size)

    # ----------------------------------------------------------------------------------------------- specs
    def _make_specs(self) -> None:
        specs = reach_specs(self.params, self.num_envs, self.device)
        self.observation_spec, self.action_spec = specs["observation"], specs["action"]
        self.reward_spec, self.done_spec = specs["reward"], specs["done"]

    # ------------------------------------------------------------------------------------------- inspection
    @property
    def positions(self) -> Tensor:
        """Agent centres ``(B, N, 2)`` (a copy)."""
        return self._s.pos.clone()

    @property
    def target(self) -> Tensor:
        """True target position ``(B, 2)`` (a copy; agents only see it with noise)."""
        return self._s.target[:, 0].clone()

    @property
    def max_steps(self) -> int:
        """The episode length at which the env truncates (what the staggered start and the warnings read)."""
        return self.params.max_steps

    @property
    def safety_metadata(self) -> SafetyMetadata:
        """What the safety layers read beyond the specs (:mod:`safe_marl.contract`): the four safe-box rows of
        each agent are hard, the separation rows are not; the first two state dims are the position; random
        actions are uniform in ``[-1, 1]`` (the thesis's, the tanh actor's range; an unclipped arena's action
        spec declares ±1000)."""
        return SafetyMetadata(hard=(True,) * 4 + (False,) * (self.params.n_signals - 4), position_dim=2,
                              make_env=functools.partial(_data_env, dataclasses.asdict(self.params)),
                              arena_dt=self.params.dt, random_bounds=(-1.0, 1.0))

    @property
    def step_count(self) -> Tensor:
        """Steps taken in the current episode of each env ``(B,)`` (what truncation reads)."""
        return self._s.steps.clone()

    @property
    def respawn_clock(self) -> Tensor:
        """Steps since each env's last reset ``(B,)`` (what the respawn reads; equal to :attr:`step_count` except
        after :meth:`set_episode_steps`)."""
        return self._s.clock.clone()

    def set_episode_steps(self, steps: Tensor) -> None:
        """Set the episode-length counters (truncation at ``max_steps``) and leave the respawn clock and
        everything else as it is: the original code evaluated on its training env and then went on counting the
        interrupted training episode's length on its own counter (DESIGN §6 row 21).

        Args:
            steps: ``(B,)`` non-negative integers (a tensor or anything ``torch.as_tensor`` reads), e.g. a
                :attr:`step_count` read before.

        Raises:
            ValueError: ``steps`` is not ``B`` non-negative integers.
        """
        steps = torch.as_tensor(steps, device=self.device)
        if steps.shape != (self.num_envs,) or steps.is_floating_point() or bool((steps < 0).any()):
            raise ValueError(f"episode steps must be {self.num_envs} non-negative integers, got {steps.tolist()}")
        self._s.steps = steps.to(torch.long).clone()

    def factory(self, **overrides) -> functools.partial:
        """A picklable constructor of this env (e.g. for collectors that build envs in worker processes).

        Args:
            **overrides: constructor arguments that replace this env's (``num_envs=``, ``seed=``, an arena field).

        Returns:
            ``functools.partial(ReachEnv, **kwargs)``: this env's constructor arguments with ``overrides``;
                calling it builds a fresh env (its state is not copied).
        """
        return functools.partial(ReachEnv, **{**self._init_kwargs, **overrides})

    def arena_state(self) -> dict[str, Tensor]:
        """Everything that fixes the env's future given the actions (for checkpoints): a dict of copies.

        Returns:
            ``pos``, ``vel``, ``target``, ``seen`` ``(B, N, 2)`` (``target`` repeated per agent, ``seen`` its noisy
                observation), ``steps`` and ``clock`` ``(B,)`` long, and ``rng``, the generator's state (a uint8
                tensor).
        """
        s = self._s
        state = {name: getattr(s, name).clone() for name in _ArenaState.FIELDS}
        state["rng"] = self._rng.get_state()
        return state

    def load_arena_state(self, state: dict[str, Tensor]) -> None:
        """Restore a state from :meth:`arena_state` (bodies are moved too on the PyBullet backend).

        Args:
            state: what :meth:`arena_state` returned, for the same ``num_envs`` and ``n_agents``; a state without
                ``clock`` (an older checkpoint's) takes ``steps`` for it.

        Raises:
            ValueError: other keys, or an entry of another shape, than this env's :meth:`arena_state`.
        """
        expected = self.arena_state()
        if "clock" not in state and "steps" in state:  # a checkpoint from before the clock had its own field
            state = {**state, "clock": state["steps"]}
        if set(state) != set(expected) or any(state[k].shape != v.shape for k, v in expected.items()):
            got = {k: tuple(v.shape) for k, v in state.items()}
            raise ValueError(f"arena state does not fit this env ({self.num_envs} envs x {self.n_agents} agents): {got}")
        s, everywhere = self._s, torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        s.respawn_free = 0
        for name in _ArenaState.FIELDS:
            setattr(s, name, state[name].to(self.device).clone())
        s.pos = self._arena.place_agents(s.pos, everywhere).to(self.device)
        self._arena.place_target(s.target[:, 0], everywhere)
        self._rng.set_state(state["rng"])

    # ------------------------------------------------------------------------------------------------ core
    def _set_seed(self, seed: int | None) -> None:
        # No seed: draw one from torch's global RNG, so ``torch.manual_seed`` still makes runs repeatable.
        self._rng.manual_seed(int(torch.randint(2**62, ()).item()) if seed is None else int(seed))

    def _reset_mask(self, tensordict: TensorDictBase | None) -> Tensor:
        ones = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        if tensordict is None:
            return ones
        root = tensordict.get("_reset", None)
        agents = tensordict.get(("agents", "_reset"), None)
        if root is None and agents is None:
            return ones
        mask = torch.zeros_like(ones)
        if root is not None:
            mask = mask | root.reshape(self.num_envs, -1).any(-1)
        if agents is not None:
            mask = mask | agents.reshape(self.num_envs, -1).any(-1)
        return mask

    def _given(self, name: str, value, shape: tuple[int, ...]) -> Tensor:
        value = torch.as_tensor(value, dtype=torch.float32, device=self.device)
        try:
            value = value.expand(shape)
        except RuntimeError:
            raise ValueError(f"reset {name} must have shape {list(shape)} or {list(shape[1:])}, got {list(value.shape)}") from None
        lo, hi = ARENA
        if not torch.isfinite(value).all() or (value < lo).any() or (value > hi).any():
            raise ValueError(f"reset {name} must be finite and inside the arena [{lo}, {hi}]^2, got {value.tolist()}")
        return value

    def _reset(self, tensordict: TensorDictBase | None = None, positions=None, target=None, **kwargs) -> TensorDictBase:
        B, N = self.num_envs, self.params.n_agents
        mask = self._reset_mask(tensordict)
        # Given values are checked before the draws, so a bad one leaves the random stream untouched too.
        given_pos = None if positions is None else self._given("positions", positions, (B, N, 2))
        given_target = None if target is None else self._given("target", target, (B, 2))
        self._reset_state(mask, given_pos, given_target)
        s, no = self._s, torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        constraint, _, _, observation, state = self._geometry.measure(s.pos, s.vel, s.seen)
        return self._pack(*self._outputs(constraint, observation, state, no, no, None, None))

    def reset_rows(self, done: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """:meth:`_reset` of the envs where ``done`` is set, giving their outputs only.

        For the fast paths (:meth:`step_and_maybe_reset`, the lean step path), which merge the reset envs' rows
        into what they carry. At thousands of envs a reset of every row, merged by ``torch.where``, took twice the
        step, mostly sorting spawns that were thrown away (``python scripts/bench_env.py``).

        Args:
            done: ``(B, 1)`` bool (or ``(B,)``), the envs to reset.

        Returns:
            the reset envs' indices ``(R,)`` and their ``("agents", ...)`` ``observation``, ``state`` and
                ``constraint`` ``(R, N, ...)``: the rows of :meth:`_reset`'s output (its flags are all false).
        """
        rows, s = self._reset_state(done.view(-1)), self._s
        constraint, _, _, observation, state = self._geometry.measure(
            s.pos.index_select(0, rows), s.vel.index_select(0, rows), s.seen.index_select(0, rows))
        return rows, {("agents", "observation"): observation, ("agents", "state"): state,
                      ("agents", "constraint"): constraint}

    def _reset_state(self, mask: Tensor, given_pos: Tensor | None = None, given_target: Tensor | None = None
                     ) -> Tensor:
        """Reset the state of the envs in ``mask`` ``(B,)`` (to ``given_*`` ``(B, ...)`` where set); return their
        indices ``(R,)``."""
        B, N, dev, std = self.num_envs, self.params.n_agents, self.device, self.params.target_noise_std
        s, rng = self._s, self._rng
        rows = mask.nonzero().squeeze(-1)
        # Draws are full-size whatever the mask, so the random stream depends only on the call sequence; what is
        # computed from them is computed for the reset rows only.
        spawn = geo.sample_spawn(B, self.params, rng, dev, rows=rows)
        target_new = geo.sample_target(B, self.params, rng, dev, rows=rows)
        noise = torch.randn(B, N, 2, generator=rng, device=dev)
        if self.params.reset_zero_step:
            # The zero-action step moves nothing in a kinematic arena and runs before the step clock starts;
            # what remains of it is the step's fresh draw of the observed target noise.
            noise = torch.randn(B, N, 2, generator=rng, device=dev)
        spawn = spawn if given_pos is None else given_pos.index_select(0, rows)
        target_new = (target_new if given_target is None else given_target.index_select(0, rows)
                      ).unsqueeze(1).expand(-1, N, 2)
        # out of place: the state may be inference tensors (the lean path steps in inference mode), which an
        # in-place write outside it may not touch
        s.pos = self._arena.place_agents(s.pos.index_put((rows,), spawn), mask)
        s.vel = s.vel.index_fill(0, rows, 0.0)
        s.target = s.target.index_put((rows,), target_new)
        self._arena.place_target(s.target[:, 0], mask)
        s.seen = s.seen.index_put((rows,), target_new + std * noise.index_select(0, rows))
        s.steps = s.steps.index_fill(0, rows, 0)
        s.clock = s.clock.index_fill(0, rows, 0)
        s.respawn_free = 0
        return rows

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._pack(*self.step_tensors(tensordict.get(ACTION, None)))

    def step_tensors(self, action: Tensor | None) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        """:meth:`_step` on plain tensors: one step of every env, for callers that read tensors (the lean step
        path) and need no TensorDict.

        Args:
            action: ``(B, N, 2)`` float32 velocities (clipped to ``[-1, 1]`` unless ``clip_actions=False``).

        Returns:
            ``(agents, done, terminated, truncated)``: ``agents`` maps ``observation`` ``(B, N, obs_dim)``,
                ``state`` ``(B, N, 4)``, ``constraint`` ``(B, N, K)``, ``reward`` and ``cost`` ``(B, N, 1)``,
                ``done`` and ``terminated`` ``(B, N, 1)`` (expanded views of the root flags: read them, do not write)
                to tensors, the keys of :meth:`_step`'s ``("agents", ...)``; the root flags are ``(B, 1)`` bool.

        Raises:
            ValueError: a missing action, or one not float32, of another shape or not finite; the env is then
                left as it was.
        """
        s = self._s
        # Every check runs before the state changes, so a bad action leaves the env as it was.
        if action is None or action.shape != self._action_shape or action.dtype != torch.float32:
            self._raise_bad_action(action)
        if not all_finite(action):
            self._raise_non_finite(action)
        # The clone keeps the stored velocity apart from a buffer the caller may overwrite in place.
        vel = action.clamp(-1.0, 1.0) if self._clip else action.clone()
        before, geometry = s.pos, self._geometry
        pos = self._arena.move_agents(before + vel * self._dt)  # on the CPU for PyBullet, the env's device
        s.steps, s.clock = s.steps + self._one_step, s.clock + self._one_step
        if self._respawn_first:  # row 20: the original code redrew the target before the reward
            self._maybe_respawn(s)
        target = s.target
        reward = geometry.reward(pos, target)
        if self._delta_reward:
            reward = reward - geometry.reward(before, target)
        s.pos, s.vel = pos, vel
        if not self._respawn_first:
            self._maybe_respawn(s)
        noise = torch.randn(s.target.shape, generator=self._rng, device=self.device)
        s.seen = s.target + noise * self._noise_std

        constraint, cost, outside, observation, state = geometry.measure(pos, vel, s.seen)
        boundary, collision, violation = self._failures
        failed = outside if boundary else None
        if collision:
            overlap = self._arena.overlapping(pos)
            failed = overlap if failed is None else failed | overlap
        if violation:
            broken = cost.view(self.num_envs, -1).amax(-1) > 0
            failed = broken if failed is None else failed | broken
        if failed is None:
            failed = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        terminated = failed.unsqueeze(-1)
        truncated = (s.steps >= self._max_steps).unsqueeze(-1) > terminated  # and not terminated (bools)
        return self._outputs(constraint, observation, state, terminated, truncated, reward, cost)

    def _maybe_respawn(self, s: _ArenaState) -> None:
        if s.respawn_free:  # on the state object: a Module attribute write goes through __setattr__
            s.respawn_free -= 1
        else:
            self._respawn(s)

    def _respawn(self, s: _ArenaState) -> None:
        """Respawn the targets due at this step, and count the steps after it on which none can be due."""
        # ``s.clock`` now counts this step (c = 1 on an episode's first). The rules test p = c + offset:
        # "every" when p mod respawn_every == 0 (after the reward: the end of step 50, 100, ...), "window" when
        # p mod respawn_every < respawn_window (after the reward p is the pre-step count: steps 0-9, 50-59, ...).
        # Before the reward (row 20) p is the original code's clock, which counted the reset's zero step.
        every, p = self._respawn_every, s.clock + self._clock_offset
        nxt = (p + self._one_step) % every  # the next step's p, mod respawn_every
        if self._respawn_each:
            respawn = (p % every == 0) & (p > 0)
            wait = (every - nxt) % every + self._one_step  # steps until the next respawn: 1 = the next step
        else:
            respawn = p % every < self._respawn_window
            wait = torch.where(nxt < self._respawn_window, 1, every - nxt + self._one_step)
        if respawn.any():
            rows = respawn.nonzero().squeeze(-1)
            fresh = geo.sample_target(self.num_envs, self.params, self._rng, self.device, rows=rows)
            s.target = s.target.index_put((rows,), fresh.unsqueeze(1).expand(-1, self.n_agents, 2))
            self._arena.place_target(s.target[:, 0], respawn)
        s.respawn_free = int(wait.min()) - 1

    def _raise_bad_action(self, action) -> None:
        expected = f"a float32 tensor of shape {list(self._action_shape)} (num_envs, n_agents, 2)"
        if action is None:
            raise ValueError(f"missing action {ACTION}; expected {expected}")
        if not isinstance(action, Tensor):
            raise ValueError(f"action {ACTION} must be {expected}, got {type(action).__name__}")
        raise ValueError(
            f"action {ACTION} has shape {list(action.shape)} and dtype {action.dtype}; expected {expected}"
        )

    def _raise_non_finite(self, action: Tensor) -> None:
        env, agent = (~torch.isfinite(action)).flatten(2).any(-1).nonzero()[0].tolist()
        rule = "they are clipped to [-1, 1]" if self.params.clip_actions else "they are applied unclipped"
        raise ValueError(
            f"non-finite action for agent {agent} in env {env}: {action[env, agent].tolist()}; "
            f"actions must be finite ({rule})"
        )

    def _outputs(
        self, constraint: Tensor, observation: Tensor, state: Tensor, terminated: Tensor, truncated: Tensor,
        reward: Tensor | None, cost: Tensor | None,
    ) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        """The output entries as tensors: agent entries ``(B, N, ...)``, then done, terminated, truncated ``(B, 1)``."""
        B, N = self.num_envs, self.n_agents
        done = terminated | truncated
        agents = {
            "observation": observation,
            "state": state,
            "constraint": constraint,
            # Expanded views (read-only use: the lean step path); _pack copies them for TorchRL.
            "done": done.unsqueeze(1).expand(B, N, 1),
            "terminated": terminated.unsqueeze(1).expand(B, N, 1),
        }
        if reward is not None:
            agents["reward"] = reward
            agents["cost"] = cost
        return agents, done, terminated, truncated

    def _pack(self, agents: dict[str, Tensor], done: Tensor, terminated: Tensor, truncated: Tensor) -> TensorDictBase:
        # Per-agent flags become copies, not expanded views: TorchRL writes into them in place on resets.
        agents["done"], agents["terminated"] = agents["done"].clone(), agents["terminated"].clone()
        agents_td = unchecked_tensordict(agents, torch.Size((self.num_envs, self.n_agents)), self.device)
        return unchecked_tensordict({"agents": agents_td, "done": done, "terminated": terminated,
                                     "truncated": truncated}, self.batch_size, self.device)

    # ----------------------------------------------------------------------------------------- rendering
    def render(self, env_index: int = 0) -> np.ndarray:
        """An image of one env (PyBullet camera or a torch top-down view).

        Args:
            env_index: which env of the batch, ``0 <= env_index < B``.

        Returns:
            RGB ``uint8`` array ``(H, W, 3)``, ``(H, W)`` being ``render_size``.

        Raises:
            ValueError: ``env_index`` outside ``[0, B - 1]``.
        """
        if not 0 <= env_index < self.num_envs:
            raise ValueError(f"env_index must be in [0, {self.num_envs - 1}], got {env_index}")
        return self._arena.render(self._s.pos.cpu(), self._s.target[:, 0].cpu(), env_index)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the backend (PyBullet's connection) and the env (TorchRL's ``close``)."""
        if getattr(self, "_arena", None) is not None:
            self._arena.close()
        super().close(raise_if_closed=raise_if_closed)

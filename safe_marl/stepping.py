"""The lean step path of training, evaluation and pre-training: policy, noise, safety layer, env step, reset, on
plain tensors.

Per iteration the batch of ``B`` envs takes one step:

    mu = actor(o)  or  U(low, high)          (the thesis's start steps; [-1, 1] on the arena)
    a~ = clip(mu + sigma * eps, low, high)    (exploration; off in evaluation)
    a  = layer.correct(a~, state, c)          (when there is a safety layer)
    env._step(a); env._reset(done) where an episode ended

TorchRL's collector and ``EnvBase.step`` wrap each step in spec checks, ``step_mdp`` and TensorDict copies; this
path calls the env's own ``_step``/``_reset`` (the env stays a TorchRL env with its specs, validated once by
the public :meth:`reset` at the start) and keeps the carried observation as tensors. The env is only driven
under ``torch.inference_mode``, so its outputs are inference tensors: read them freely, copy them
(``.clone()``) before handing them to autograd. The draws match the TorchRL policy of
:meth:`~safe_marl.algorithms.DDPGAgents.policy` (``torch.rand`` for the start steps, ``torch.randn`` for the
noise, both on torch's global RNG), so the same seed gives the same run either way.

**Staggered starts.** ``B`` envs that reset together truncate together (at ``max_steps``) as long as the
untrained actors rarely fail, so all their episodes end on one iteration and the thesis schedule
(``min(L, 10)`` updates per finished episode) delivers every env's updates at once. With ``stagger=True`` the
first episode of env ``b`` is cut (as a truncation: stored as not terminated, so it still bootstraps) after
``max_steps - floor(b * max_steps / B)`` steps: env 0 runs a full first episode, and from then on one env
ends an episode every ``max_steps / B`` iterations, the per-env cadence of one env run ``B`` times faster.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from safe_marl.compat import unchecked_tensordict
from safe_marl.contract import random_action_bounds
from safe_marl.exploration import gaussian_exploration, uniform_actions

AGENTS = "agents"
_NEVER = 2**62
_CARRIED = ("observation", "state", "constraint")  # what a step starts from


class Corrector(Protocol):
    """What the step path needs of a safety layer (:class:`~safe_marl.safety.SafetyLayer` is one): the
    corrected actions ``(B, N, 2)``, the multipliers (unused here) and the infeasible rows ``(B, N)`` bool."""

    def correct(self, mu: Tensor, state: Tensor, constraint: Tensor, check: bool = True,
                multipliers: bool = True) -> tuple[Tensor, Tensor | None, Tensor]: ...


@dataclass
class Step:
    """One step of the env batch, every field ``(B, ...)``.

    ``observation``/``next_observation`` ``(B, N, D)`` (``next`` before any reset), ``state`` ``(B, N, 4)``
    and ``constraint`` ``(B, N, K)`` before the step, ``proposal`` (after the noise) and ``action`` (executed:
    after the safety layer) ``(B, N, 2)``, ``reward``/``cost`` ``(B, N, 1)``, ``terminated``/``done``
    ``(B, 1)`` bool (``done`` includes truncations) and their per-agent versions ``agent_terminated``/
    ``agent_done`` ``(B, N, 1)`` (expanded views of the root flags: read them, do not write into them),
    ``infeasible`` ``(B, N)`` bool or ``None`` without a layer.
    """

    observation: Tensor
    state: Tensor
    constraint: Tensor
    proposal: Tensor
    action: Tensor
    reward: Tensor
    cost: Tensor
    next_observation: Tensor
    terminated: Tensor
    done: Tensor
    agent_terminated: Tensor
    agent_done: Tensor
    infeasible: Tensor | None
    next_constraint: Tensor | None = None  # (B, N, K) signals after the step (before any reset)
    next_state: Tensor | None = None  # (B, N, 4) states after the step (before any reset)
    ended: bool | None = None  # whether any episode ended (done.any(), known to the path; None: not computed)


def per_agent(flag: Tensor, n_agents: int) -> Tensor:
    """An env's root flag ``(*B, 1)`` as every agent's, ``(*B, N, 1)``: an expanded view (read it, do not write
    into it), for envs whose done spec has root flags only."""
    return flag.unsqueeze(-2).expand(*flag.shape[:-1], n_agents, 1)


def _own_method(env, name: str):
    """``env.name`` where ``env``'s own class defines it, else ``None``: a ``TransformedEnv`` forwards unknown
    attributes to its base env, whose fast path would step past the transforms."""
    return getattr(env, name) if hasattr(type(env), name) else None


def first_episode_cuts(num_envs: int, max_steps: int) -> Tensor:
    """Step of each env's first episode at which the staggered start truncates it: ``max_steps - floor(b T / B)``."""
    return max_steps - torch.arange(num_envs) * max_steps // num_envs


class StepPath:
    """Steps a batched multi-agent env (any that meets :mod:`safe_marl.contract`; the arena's is the fastest) under
    a policy, noise and an optional safety layer.

    Args:
        env: the env (its ``_step``/``_reset`` are driven directly; ``step_tensors``, plain tensors in and out,
            in place of ``_step`` where the env has it, as :class:`~safe_marl.envs.ReachEnv` does).
        act: the deterministic policy ``(B, N, D) -> (B, N, 2)`` (see :func:`actor_of`).
        safety: the safety layer, or ``None``.
        noise_std: std of the exploration noise (``explore=True`` steps).
        stagger: cut the first episodes as in the module docstring.
        direct_start: the start steps' uniform actions are executed as drawn, without noise and safety layer
            (``algo.random_start=direct``, the original code, DESIGN §6 row 12); else they go through both.
        frozen_target: the policy reads, in every step of an episode, the noisy target of the episode's reset
            observation, while every other dim (positions, velocities) and the layer's inputs stay current: the
            original code's evaluation, which never assigned the next observation (DESIGN §6 row 19). Needs the
            env's ``observation_target_index``.
    """

    def __init__(self, env, act: Callable[[Tensor], Tensor], safety: Corrector | None = None,
                 noise_std: float = 0.0, stagger: bool = False, direct_start: bool = False,
                 frozen_target: bool = False):
        self.env, self.act, self.safety, self.noise_std, self.stagger = env, act, safety, float(noise_std), stagger
        self.direct_start = direct_start
        self._target_dims = env.observation_target_index if frozen_target else None
        self._held_target = None  # (B, N, 2): the reset observation's target part, under frozen_target
        spec = env.full_action_spec_unbatched[AGENTS, "action"]
        self.low, self.high = spec.space.low.to(env.device), spec.space.high.to(env.device)
        B, N = env.num_envs, env.n_agents
        self._shape = (B, N, spec.shape[-1])  # A, the action spec's
        # per-agent done/terminated flags where the env has them (the arena); else each agent takes its env's
        self._agent_flags = (AGENTS, "done") in env.full_done_spec.keys(True, True)
        self._agents_in = unchecked_tensordict({}, torch.Size((B, N)), env.device)
        self._step_in = unchecked_tensordict({AGENTS: self._agents_in}, env.batch_size, env.device)
        self._reset_in = unchecked_tensordict({}, env.batch_size, env.device)
        # the env's step on plain tensors where its own class has one (ReachEnv), else its TensorDict ``_step``
        self._env_step = _own_method(env, "step_tensors") or self._step_through_tensordict
        self._env_reset_rows = _own_method(env, "reset_rows") or self._reset_through_tensordict
        # 0-dim constants: a Python number in an op is wrapped into a new tensor on every call
        # the random actions' range (A,): the env's published one, else its action spec's bounds
        random_low, random_high = random_action_bounds(env)
        self._random_low, self._random_span = random_low, random_high - random_low
        self._noise, self._noise_of = torch.tensor(self.noise_std, device=env.device), self.noise_std
        self.observation = self.state = self.constraint = None
        self._t = torch.zeros(B, dtype=torch.long, device=env.device)
        self._one_step = torch.ones((), dtype=torch.long, device=env.device)
        self._cut = torch.full((B,), _NEVER, dtype=torch.long, device=env.device)
        self._staggering = False

    exact = True  # carrier() holds everything the next step needs (exact checkpoints)

    # ------------------------------------------------------------------------------------------------ state
    def reset(self) -> None:
        """Reset every env (through the public, validating :meth:`reset`) and start the staggered first episodes."""
        with torch.inference_mode():
            out = self.env.reset()
        self._carry(out)
        if self._target_dims is not None:
            self._held_target = self.observation.index_select(-1, self._target_dims)
        self._t.zero_()
        self._cut.fill_(_NEVER)
        limit = getattr(self.env, "max_steps", None)  # an env without a known episode length starts unstaggered
        if self.stagger and self.env.num_envs > 1 and isinstance(limit, int):
            self._cut.copy_(first_episode_cuts(self.env.num_envs, limit))
            self._cut[self._cut >= limit] = _NEVER  # the env truncates those itself
        self._staggering = bool((self._cut < _NEVER).any())

    def _carry(self, out: TensorDictBase) -> None:
        agents = out.get(AGENTS)
        self.observation, self.state, self.constraint = (
            agents.get("observation"), agents.get("state"), agents.get("constraint"))

    def carrier(self) -> TensorDict:
        """What the next step starts from (for exact checkpoints): the carried observation and episode clocks."""
        B, N = self.env.num_envs, self.env.n_agents
        agents = TensorDict({"observation": self.observation, "state": self.state, "constraint": self.constraint},
                            batch_size=[B, N])
        return TensorDict({AGENTS: agents, "episode_step": self._t.clone(), "first_cut": self._cut.clone()},
                          batch_size=[B])

    def load_carrier(self, carrier: TensorDictBase) -> None:
        if carrier.batch_size != self.env.batch_size or "first_cut" not in carrier.keys():
            raise ValueError(f"checkpoint carrier does not fit this env batch ({self.env.num_envs} envs)")
        agents = carrier.get(AGENTS)
        self.observation, self.state, self.constraint = (
            agents.get("observation").clone(), agents.get("state").clone(), agents.get("constraint").clone())
        self._t.copy_(carrier.get("episode_step"))
        self._cut.copy_(carrier.get("first_cut"))
        self._staggering = bool((self._cut < _NEVER).any())

    # ------------------------------------------------------------------------------------------------- step
    def _step_through_tensordict(self, action: Tensor) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
        # the step's input as TorchRL's would hold it: the carried observations beside the action (an env
        # transform may read them, e.g. safe_marl.safety.SafetyTransform)
        for key, value in zip(_CARRIED, (self.observation, self.state, self.constraint)):
            self._agents_in.set(key, value)
        self._agents_in.set("action", action)
        out = self.env._step(self._step_in)
        return (dict(out.get(AGENTS).items()), out.get("done"), out.get("terminated"), out.get("truncated"))

    def step(self, random: bool = False, explore: bool = True) -> Step:
        """One step of every env: uniform actions if ``random`` else the policy, plus noise if ``explore``."""
        # Inference mode: ~20% cheaper per op than no_grad at these sizes; every input is data, never a weight.
        # Entered here rather than as a decorator, whose wrapper costs several times the block (bench_micro.py).
        with torch.inference_mode():
            return self._step(random, explore)

    def _step(self, random: bool, explore: bool) -> Step:
        obs = self.observation
        if random:  # U(low, high) (contract.random_action_bounds), as UniformStart draws it
            mu = uniform_actions(self._shape, self._random_low, self._random_span, obs.device)
        else:
            mu = self.act(obs)
        direct = random and self.direct_start
        if explore and self.noise_std > 0 and not direct:
            if self._noise_of != self.noise_std:  # noise_std was changed since
                self._noise, self._noise_of = torch.tensor(float(self.noise_std), device=obs.device), self.noise_std
            mu = gaussian_exploration(mu, self._noise, self.low, self.high)
        action, infeasible = mu, None
        if self.safety is not None:
            if direct:
                infeasible = torch.zeros(self._shape[:2], dtype=torch.bool, device=obs.device)
            else:
                # no input check: state and constraint are the env's outputs, and the env checks the action
                action, _, infeasible = self.safety.correct(mu, self.state, self.constraint, check=False,
                                                            multipliers=False)
        agents, done, terminated, _ = self._env_step(action)
        next_obs = agents["observation"]
        if self._agent_flags:
            agent_done, agent_terminated = agents["done"], agents["terminated"]
        else:  # an env with root flags only: every agent shares its env's
            agent_done, agent_terminated = per_agent(done, self._shape[1]), per_agent(terminated, self._shape[1])
        if self._staggering:
            self._t += self._one_step
            cut = self._t >= self._cut
            if cut.any():  # a truncation: done, not terminated
                done, agent_done = done | cut.unsqueeze(-1), agent_done | cut.view(-1, 1, 1)
            self._t.masked_fill_(done.squeeze(-1), 0)
            self._cut.masked_fill_(done.squeeze(-1), _NEVER)
            self._staggering = bool((self._cut < _NEVER).any())
        ended = bool(done.any())
        step = Step(obs, self.state, self.constraint, mu, action, agents["reward"], agents["cost"], next_obs,
                    terminated, done, agent_terminated, agent_done, infeasible, agents["constraint"],
                    agents["state"], ended)
        if self._target_dims is not None:  # row 19: the next input keeps the reset's target
            next_obs = next_obs.index_copy(-1, self._target_dims, self._held_target)
        self.observation, self.state, self.constraint = next_obs, agents["state"], agents["constraint"]
        if ended:
            self._reset_done(done)
        return step

    def _reset_through_tensordict(self, done: Tensor) -> tuple[Tensor, dict]:
        """An env's ``reset_rows`` from its ``_reset``, for envs without one."""
        self._reset_in.set("_reset", done)
        agents = self.env._reset(self._reset_in).get(AGENTS)
        rows = done.view(-1).nonzero().squeeze(-1)
        return rows, {(AGENTS, key): agents.get(key).index_select(0, rows) for key in _CARRIED}

    def _reset_done(self, done: Tensor) -> None:
        rows, fresh = self._env_reset_rows(done)
        # out of place: the carried tensors are the last step's next_* entries
        self.observation, self.state, self.constraint = (
            carried.index_put((rows,), fresh[AGENTS, key])
            for carried, key in zip((self.observation, self.state, self.constraint), _CARRIED))
        if self._target_dims is not None:
            self._held_target = self._held_target.index_put(
                (rows,), fresh[AGENTS, "observation"].index_select(-1, self._target_dims))

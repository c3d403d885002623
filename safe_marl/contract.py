"""The contract between a multi-agent env and the safety layers: what an env publishes, read from its specs.

An env the layers can guard is a TorchRL ``EnvBase`` with a group of ``N`` agents (default ``"agents"``) whose
entries have shape ``(B, N, ...)`` (``B``: the env's batch size, possibly empty):

- ``(group, "state")`` ``(B, N, S)`` in the observation spec: what the constraint model reads;
- ``(group, "constraint")`` ``(B, N, K)`` in the observation spec: the safety signals, ``c_k(s) <= 0`` is safe;
- ``(group, "cost")`` ``(B, N, 1)`` in the reward spec: what a Lagrangian learner prices;
- ``(group, "action")`` ``(B, N, A)`` in the action spec, **bounded**: the one source of the action bounds (what
  the layers project onto, what pre-training samples from) and of ``A``.

Optionally, the env has an attribute ``safety_metadata`` (:class:`SafetyMetadata`): which signal rows are hard
(the joint projection keeps those first), how many leading state dims are positions, a factory of fresh envs for
pre-training, and (the arena only) its step for the exact signal gradients. Nothing else is read.
:func:`check_safe_env` (also ``safe_marl.envs.check_safe_env``) reads all of it and says, one line each, what an
env lacks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

GROUP = "agents"


@dataclass(frozen=True)
class SafetyMetadata:
    """What an env may publish beyond its specs, as ``env.safety_metadata``.

    Args:
        hard: ``(K,)`` flags, one per signal row: ``True`` for a row the joint projection must keep (a hard
            constraint, e.g. the arena's safe box), ``False`` for one it may relax. Without metadata no row is hard.
        position_dim: how many leading dims of each agent's state are its position (what a position-only
            constraint model reads); ``None``: not published.
        make_env: ``make_env(num_envs, seed)`` builds a fresh env of the same task, which the constraint-model
            pre-training collects its random transitions from; ``None``: it collects from the env itself.
        arena_dt: the integration step, for the reach arena only: its kinematics ``x' = x + dt a`` and signal
            layout have exact gradients, which ``safety.signal_model=analytic`` and the pre-training's quality check
            use (:mod:`safe_marl.safety.analytic`); ``None`` for every other env.
        random_bounds: ``(low, high)`` of the uniform random actions (the pre-training's data, the start steps),
            where they differ from the action spec's bounds (:func:`random_action_bounds`); ``None``: the spec's.
    """

    hard: tuple[bool, ...] = ()
    position_dim: int | None = None
    make_env: Callable[[int, int], object] | None = None
    arena_dt: float | None = None
    random_bounds: tuple[float, float] | None = None


@dataclass(frozen=True)
class SafeEnvSpec:
    """The sizes and bounds of an env under the contract (:func:`check_safe_env`).

    Attributes:
        group: the agents' group key.
        n_agents: ``N``; ``state_dim``: ``S``; ``n_signals``: ``K``; ``action_dim``: ``A``.
        low, high: ``(A,)`` per-dim action bounds of one agent (finite, ``low <= high``), as floats.
        hard: ``(K,)`` hard-row flags (all ``False`` without metadata).
        position_dim: leading state dims that are positions, or ``None``.
    """

    group: str
    n_agents: int
    state_dim: int
    n_signals: int
    action_dim: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    hard: tuple[bool, ...]
    position_dim: int | None = None

    def bounds(self, device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
        """The per-dim action bounds as tensors.

        Args:
            device: where the tensors go.

        Returns:
            ``(low, high)``, each ``(A,)`` float32 on ``device``.
        """
        return (torch.tensor(self.low, dtype=torch.float32, device=device),
                torch.tensor(self.high, dtype=torch.float32, device=device))

    @property
    def scalar_bounds(self) -> tuple[float, float] | None:
        """``(low, high)`` when every action dim has the same bounds, else ``None``."""
        return (self.low[0], self.high[0]) if len(set(self.low)) == 1 and len(set(self.high)) == 1 else None


def rival_index(n_agents: int, device: torch.device | str = "cpu") -> Tensor:
    """Rivals of each agent in increasing index order (the order of rgsm's rival actions ``a^R`` and of the
    arena's pair signals).

    Example:
        >>> rival_index(3).tolist()
        [[1, 2], [0, 2], [0, 1]]

    Args:
        n_agents: ``N``.
        device: where the index goes.

    Returns:
        ``(N, N - 1)`` long: row ``i`` lists every ``j != i`` in increasing order (shape ``(1, 0)`` for one agent).
    """
    idx = torch.arange(n_agents, device=device).expand(n_agents, n_agents)
    keep = ~torch.eye(n_agents, dtype=torch.bool, device=device)
    return idx[keep].view(n_agents, n_agents - 1)


def random_action_bounds(env, group: str = GROUP) -> tuple[Tensor, Tensor]:
    """``(low, high)`` ``(A,)`` float32 on the env's device: the range of uniform random actions, the env's
    ``safety_metadata.random_bounds`` where it publishes them (the arena: ``[-1, 1]``, its tanh actor's range,
    also when its unclipped action spec declares ±1000), else its action spec's bounds.

    Args:
        env: a TorchRL env with a bounded ``(group, "action")`` entry in its action spec.
        group: the agents' group key.

    Returns:
        ``(low, high)``, each ``(A,)`` float32 on ``env.device``: one agent's bounds (those of the first agent
            and env where the spec's vary).

    Raises:
        KeyError: the action spec has no ``(group, "action")``.
    """
    low, high = spec_action_bounds(env, group)
    chosen = metadata(env).random_bounds
    if chosen is not None:
        low, high = torch.full_like(low, chosen[0]), torch.full_like(high, chosen[1])
    return low.to(env.device, torch.float32), high.to(env.device, torch.float32)


def spec_action_bounds(env, group: str = GROUP) -> tuple[Tensor, Tensor]:
    """One agent's action bounds ``(A,)`` as the action spec declares them (what the env executes and clips to),
    in the spec's dtype on ``env.device`` (those of the first agent and env where the spec's vary).

    Raises:
        KeyError: the action spec has no ``(group, "action")``.
    """
    spec = env.full_action_spec_unbatched[group, "action"]
    a = spec.shape[-1]
    return spec.space.low.reshape(-1, a)[0].to(env.device), spec.space.high.reshape(-1, a)[0].to(env.device)


def metadata(env) -> SafetyMetadata:
    """``env.safety_metadata``, or the empty metadata where the env publishes none.

    Args:
        env: any env; an attribute ``safety_metadata`` that is not a :class:`SafetyMetadata` counts as none
            (:func:`check_safe_env` refuses it).

    Returns:
        The env's :class:`SafetyMetadata`, else ``SafetyMetadata()`` (no hard row, nothing published).
    """
    meta = getattr(env, "safety_metadata", None)
    return meta if isinstance(meta, SafetyMetadata) else SafetyMetadata()


class SafeEnvError(ValueError):
    """An env breaks the contract; the message has one line per problem."""


def _leaf(spec, key: tuple[str, ...]):
    try:
        return spec[key]
    except KeyError:
        return None


def _problems(env, group: str) -> tuple[list[str], dict]:
    """Every breach of the contract (one line each) and what could be read."""
    problems, found = [], {}
    batch = tuple(getattr(env, "batch_size", ()))
    specs = {"observation": "full_observation_spec", "reward": "full_reward_spec", "action": "full_action_spec"}
    leaves = {"state": "observation", "constraint": "observation", "cost": "reward", "action": "action"}
    read = {}
    for name, where in leaves.items():
        spec = getattr(env, specs[where], None)
        leaf = _leaf(spec, (group, name)) if spec is not None else None
        if leaf is None:
            problems.append(f"missing key ({group!r}, {name!r}) in the {where} spec")
            continue
        shape = tuple(leaf.shape)
        if len(shape) != len(batch) + 2 or shape[:len(batch)] != batch:
            problems.append(f"({group!r}, {name!r}) has shape {shape}; expected (*batch={batch}, N, size)")
            continue
        read[name] = (leaf, shape[len(batch)], shape[-1])
    agents = {n for _, n, _ in read.values()}
    if len(agents) > 1:
        problems.append("the agent counts differ: " + ", ".join(f"{k} has N={n}" for k, (_, n, _) in read.items()))
    if "cost" in read and read["cost"][2] != 1:
        problems.append(f"({group!r}, 'cost') has size {read['cost'][2]} per agent; expected 1")
    if "action" in read:
        leaf = read["action"][0]
        space = getattr(leaf, "space", None)
        low, high = getattr(space, "low", None), getattr(space, "high", None)
        if low is None or high is None:
            problems.append(f"({group!r}, 'action') is not bounded ({type(leaf).__name__}); the layers project onto "
                            "its bounds: declare a Bounded spec")
        else:
            low, high = low.reshape(-1, read["action"][2])[0], high.reshape(-1, read["action"][2])[0]
            # TorchRL's Unbounded float spec reports float32's finite extremes as its space: not a bound
            limit = torch.finfo(torch.float32).max / 2
            if not (bool(torch.isfinite(low).all() & torch.isfinite(high).all())
                    and bool((low.abs() < limit).all() & (high.abs() < limit).all())):
                problems.append(f"({group!r}, 'action') is unbounded (low {low.tolist()}, high {high.tolist()}); "
                                "declare finite bounds")
            elif bool((low > high).any()):
                problems.append(f"({group!r}, 'action') has low > high ({low.tolist()} vs {high.tolist()})")
            else:
                found["low"], found["high"] = tuple(low.tolist()), tuple(high.tolist())
    meta = getattr(env, "safety_metadata", None)
    if meta is not None and not isinstance(meta, SafetyMetadata):
        problems.append(f"env.safety_metadata is a {type(meta).__name__}; expected safe_marl.contract.SafetyMetadata")
        meta = None
    if meta is not None and meta.hard and "constraint" in read and len(meta.hard) != read["constraint"][2]:
        problems.append(f"safety_metadata.hard has {len(meta.hard)} flags; expected one per signal "
                        f"(K={read['constraint'][2]})")
    if meta is not None and meta.position_dim is not None and "state" in read \
            and not 1 <= meta.position_dim <= read["state"][2]:
        problems.append(f"safety_metadata.position_dim={meta.position_dim}; expected 1..S={read['state'][2]}")
    found.update({k: v[2] for k, v in read.items()}, n_agents=next(iter(agents), None), meta=meta)
    return problems, found


def check_safe_env(env, group: str = GROUP) -> SafeEnvSpec:
    """Check that ``env`` publishes what the safety layers read (beside TorchRL's ``check_env_specs``), and read
    its sizes, action bounds and metadata (what :func:`~safe_marl.safety.build_safety_layer` builds from).

    Example:
        >>> from safe_marl.envs import ReachEnv, check_safe_env
        >>> spec = check_safe_env(ReachEnv(n_agents=3, num_envs=2))
        >>> spec.n_agents, spec.state_dim, spec.n_signals, spec.action_dim, spec.low, spec.high
        (3, 4, 8, 2, (-1.0, -1.0), (1.0, 1.0))

    Args:
        env: a TorchRL ``EnvBase`` (any object with the specs is read the same way).
        group: the agents' group key of the contract's entries.

    Returns:
        The env's :class:`SafeEnvSpec`.

    Raises:
        SafeEnvError: one line per breach of the contract (missing key, wrong shape, unbounded action, bad
            metadata).
    """
    problems, found = _problems(env, group)
    if problems:
        name = type(env).__name__
        raise SafeEnvError(f"{name} does not meet the safe env contract (docs/env_contract.md):\n  "
                           + "\n  ".join(problems))
    meta, k = found["meta"], found["constraint"]
    hard = tuple(bool(h) for h in meta.hard) if meta is not None and meta.hard else (False,) * k
    return SafeEnvSpec(group, found["n_agents"], found["state"], k, found["action"], found["low"], found["high"],
                       hard, meta.position_dim if meta is not None else None)


def require_action_dim(spec: SafeEnvSpec, allowed: Sequence[int], what: str) -> None:
    """Refuse, in one line, a part that works only for some action sizes.

    Args:
        spec: the env's sizes (:func:`check_safe_env`).
        allowed: the action sizes ``A`` the part works for.
        what: the part, for the message (``"safety.solver='exact'"``).

    Raises:
        ValueError: ``spec.action_dim`` is not in ``allowed``.
    """
    if spec.action_dim not in allowed:
        raise ValueError(f"{what} works for {'/'.join(map(str, allowed))}-D actions; this env's are "
                         f"{spec.action_dim}-D")

"""The TensorDict modules of the collector's policy: the actor's key wrapper and the start-step switches."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor
from torchrl.envs.utils import ExplorationType, exploration_type

from safe_marl.exploration import gaussian_exploration, uniform_actions

AGENTS = "agents"
ACTION = (AGENTS, "action")
PROPOSED = (AGENTS, "action_proposed")


class KeyModule(TensorDictModuleBase):
    """``tensordict[out_key] = module(*tensordict[in_keys])``, like ``TensorDictModule`` minus its output cast.

    ``TensorDictModule`` passes every output through ``TensorDict.from_any``, which looks for pandas on disk at
    each call (``python scripts/bench_micro.py`` times the two).

    Args:
        module: the network, called with the tensors of ``in_keys`` in order.
        in_keys: the keys it reads (e.g. ``[("agents", "observation")]``).
        out_key: the key its output is written to (e.g. ``("agents", "action")``).
    """

    def __init__(self, module: torch.nn.Module, in_keys: list, out_key):
        super().__init__()
        self.module, self.in_keys, self.out_keys = module, list(in_keys), [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``module(*tensordict[in_keys])`` under ``out_key``; returns ``tensordict`` (changed in place)."""
        return tensordict.set(self.out_keys[0], self.module(*(tensordict.get(k) for k in self.in_keys)))


def _uniform_like(reference: Tensor, action_dim: int, low: float | Tensor, high: float | Tensor) -> Tensor:
    """Uniform actions in ``[low, high]``, ``(*batch, N, A)`` for a reference ``(*batch, N, f)``."""
    return uniform_actions((*reference.shape[:-1], action_dim), low, high - low, reference.device)


class GaussianNoise(TensorDictModuleBase):
    """``action <- clip(action + std N(0, 1), low, high)`` (:func:`~safe_marl.exploration.gaussian_exploration`),
    off under ``DETERMINISTIC`` exploration, as TorchRL's ``AdditiveGaussianModule`` with a constant sigma.

    Args:
        std: the noise's standard deviation.
        low, high: the action bounds ``(A,)``.
        action_key: the key of the action it perturbs in place.
    """

    def __init__(self, std: float, low: Tensor, high: Tensor, action_key=(AGENTS, "action")):
        super().__init__()
        self.in_keys = self.out_keys = [action_key]
        self.register_buffer("std", torch.tensor(float(std), device=low.device))
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Add the clipped noise to the action in place, under ``RANDOM`` (or unset) exploration only."""
        if exploration_type() in (ExplorationType.RANDOM, None):
            key = self.out_keys[0]
            tensordict.set(key, gaussian_exploration(tensordict.get(key), self.std, self.low, self.high))
        return tensordict


class UniformStart(TensorDictModuleBase):
    """The actor, or uniform random actions in the bounds while ``random`` is set (the thesis's start steps).

    With ``random_start=through_policy`` the random actions still go through the noise and safety modules
    that follow, so exploration is safe from the first step; with ``direct`` a :class:`DirectStart` at the end
    of the policy replaces them.

    Attributes:
        random: a 0-dim bool buffer, the start-step switch: set at construction, and while the start steps last.

    Args:
        actor: the actor module (its ``in_keys`` and ``out_keys`` become this module's).
        action_dim: ``A``, each agent's action size (the env's action spec).
        low, high: the range of the random actions, scalars or ``(A,)``
            (:func:`~safe_marl.contract.random_action_bounds`; the arena's: the tanh actor's, ``[-1, 1]``).
    """

    def __init__(self, actor: TensorDictModuleBase, action_dim: int, low: float | Tensor = -1.0,
                 high: float | Tensor = 1.0):
        super().__init__()
        self.actor, self.action_dim, self.low, self.high = actor, action_dim, low, high
        self.in_keys, self.out_keys = list(actor.in_keys), list(actor.out_keys)
        # A buffer, not a bool, so that collectors that copy the policy to workers sync it with the weights.
        self.register_buffer("random", torch.ones((), dtype=torch.bool))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The actor's action, or while ``random`` a uniform ``(*B, N, A)`` draw under its out key."""
        if not self.random:
            return self.actor(tensordict)
        action = _uniform_like(tensordict.get(self.in_keys[0]), self.action_dim, self.low, self.high)
        return tensordict.set(self.out_keys[0], action)


class DirectStart(TensorDictModuleBase):
    """While ``random`` is set, execute fresh uniform random actions as drawn: no noise, no safety layer.

    The original code's start steps (DESIGN.md §6 row 12). It sits last in the policy, so the keys the safety
    layer writes stay present on every step; while random they are rewritten to say what happened: the
    proposal ``("agents", "action_proposed")`` is the executed action and every other layer output (correction,
    multiplier, infeasible flag) is zero.

    Args:
        random: the flag tensor shared with :class:`UniformStart` (one switch for both).
        layer_keys: the out_keys of the safety layer before it (none without a layer).
        reference_key: a ``(*batch, N, f)`` entry that gives the batch shape.
        action_dim, low, high: as :class:`UniformStart`'s.
    """

    def __init__(self, random: Tensor, layer_keys: Sequence = (), reference_key=(AGENTS, "observation"),
                 *, action_dim: int, low: float | Tensor = -1.0, high: float | Tensor = 1.0):
        super().__init__()
        self.register_buffer("random", random)
        self.action_dim, self.low, self.high = action_dim, low, high
        self.zero_keys = [k for k in layer_keys if k not in (ACTION, PROPOSED)]
        self.proposed = PROPOSED in list(layer_keys)
        self.in_keys = [reference_key]
        self.out_keys = [ACTION, *([PROPOSED] if self.proposed else []), *self.zero_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """While ``random``: a uniform ``(*B, N, A)`` action, as the proposal too, and zeros for the layer's
        other outputs; else ``tensordict`` as it is."""
        if not self.random:
            return tensordict
        action = _uniform_like(tensordict.get(self.in_keys[0]), self.action_dim, self.low, self.high)
        tensordict.set(ACTION, action)
        if self.proposed:
            tensordict.set(PROPOSED, action)
        for key in self.zero_keys:
            tensordict.set(key, torch.zeros_like(tensordict.get(key)))
        return tensordict


def exploration_policy(start: UniformStart, noise: GaussianNoise, safety_layer: TensorDictModuleBase | None,
                       random_start: str) -> TensorDictSequential:
    """``start/actor -> noise -> safety layer [-> direct start]``: a learner's collector policy.

    The noise is off under ``DETERMINISTIC`` exploration. With ``random_start="direct"`` a last module replaces
    the action by a uniform draw while ``start.random`` is set (no noise, no layer).
    """
    modules = [start, noise] + ([safety_layer] if safety_layer is not None else [])
    if random_start == "direct":
        layer_keys = safety_layer.out_keys if safety_layer is not None else ()
        modules.append(DirectStart(start.random, layer_keys, action_dim=start.action_dim, low=start.low,
                                   high=start.high))
    return TensorDictSequential(*modules)

"""The safety layer as a TorchRL env transform: ``TransformedEnv(env, SafetyTransform(layer))``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, Transform

from safe_marl.contract import check_safe_env
from safe_marl.safety.build import build_safety_layer
from safe_marl.safety.joint_layer import JointSafetyLayer
from safe_marl.safety.layer import SafetyLayer

AGENTS = "agents"
ACTION, STATE, CONSTRAINT = (AGENTS, "action"), (AGENTS, "state"), (AGENTS, "constraint")
EXECUTED = (AGENTS, "executed")
EXECUTED_KEYS = tuple((*EXECUTED, name) for name in ("action", "correction", "infeasible"))


class SafetyTransform(Transform):
    """Correct the proposed action before the base env steps, as part of the env's dynamics.

    Before every step the wrapped layer (:class:`~safe_marl.safety.layer.SafetyLayer` or
    :class:`~safe_marl.safety.joint_layer.JointSafetyLayer`) maps the proposal ``mu`` to ``a* = layer(mu, s, c)``
    (the layer's own ``correct``, see its docstring for the projection) and the base env executes ``a*``.

    **Proposal, not executed action, in the data.** TorchRL steps a ``TransformedEnv`` on a shallow copy of the
    input, so the tensordict a collector stores keeps the *proposal* ``mu`` under ``("agents", "action")``: the
    layer belongs to the env, and a critic learns ``Q(s, mu)`` of the safe-wrapped MDP. The policy-module form
    (``actor -> noise -> layer -> env``, the default) stores the executed ``a*`` there instead, so its critic
    learns ``Q(s, a*)`` of the plain env. What the env executed is published under ``"next"``.

    Reads, from the tensordict given to ``step``: ``("agents", "action")`` ``(*B, N, A)`` (the proposal),
    ``("agents", "state")`` ``(*B, N, S)`` and ``("agents", "constraint")`` ``(*B, N, K)`` (the observations of
    the current step, which the env wrote at the reset or previous step). Writes into the step's ``"next"``
    (declared in the observation spec, so they are carried to the next root by ``step_mdp``, and are zeros /
    ``False`` after a reset, where no action has run yet):

    - ``("agents", "executed", "action")`` ``(*B, N, A)``: ``a*``, what the base env received;
    - ``("agents", "executed", "correction")`` ``(*B, N, 1)``: ``||a* - mu||``;
    - ``("agents", "executed", "infeasible")`` ``(*B, N, 1)`` bool: the layer found no action meeting its rows.

    These are not the policy form's ``("agents", "safety", ...)`` keys, which describe the current step at the
    root; as observations, these would sit at the root one step late, so they live under their own node.

    Args:
        layer: the safety layer, e.g. from :func:`~safe_marl.safety.build_safety_layer`; its model's ``N`` and
            ``K`` (and ``S``, ``A`` where it has them) must match the env's specs, which is checked (one-line
            ``ValueError``) when the ``TransformedEnv`` first builds its specs, at the latest at its first reset.

    Raises:
        ValueError: ``layer`` is neither a ``SafetyLayer`` nor a ``JointSafetyLayer``; later, when the specs are
            built, a layer whose sizes do not fit the env, or an env that breaks the contract
            (:class:`~safe_marl.contract.SafeEnvError`); at a step, an input without the action, state or
            constraint.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from safe_marl.envs import ReachEnv
        >>> from safe_marl.safety import PretrainSettings, SafetyTransform, build_safety_layer
        >>> env = ReachEnv(n_agents=2, num_envs=4, seed=0)
        >>> tiny = PretrainSettings(epochs=1, steps_per_epoch=200, eval_steps=20, num_envs=20, quality_steps=0)
        >>> layer, _ = build_safety_layer(env, model="rsgsm", pretrain=tiny, progress=False)
        >>> safe_env = TransformedEnv(env, SafetyTransform(layer))
        >>> data = safe_env.rollout(3)
        >>> data["agents", "action"].shape, data["next", "agents", "executed", "action"].shape
        (torch.Size([4, 3, 2, 2]), torch.Size([4, 3, 2, 2]))
        >>> data["next", "agents", "executed", "infeasible"].dtype
        torch.bool
    """

    def __init__(self, layer: SafetyLayer | JointSafetyLayer):
        if not isinstance(layer, (SafetyLayer, JointSafetyLayer)):
            raise ValueError(f"SafetyTransform wraps a SafetyLayer or JointSafetyLayer, got {type(layer).__name__}")
        super().__init__(in_keys=[], out_keys=[])
        self.layer = layer

    @classmethod
    def from_env(cls, env: EnvBase, model: str = "rsgsm", **build_kwargs) -> SafetyTransform:
        """The transform of :func:`~safe_marl.safety.build_safety_layer` ``(env, model, **build_kwargs)``'s layer
        (its pre-training log is dropped: call ``build_safety_layer`` for it).

        Args:
            env: the env to build the layer for (the base env the transform will wrap).
            model: ``"rasm"``, ``"rsgsm"``, ``"rgsm"`` or ``"joint"``.
            **build_kwargs: any other argument of ``build_safety_layer`` (``solver``, ``pretrain``, ``checkpoint``,
                ...).

        Returns:
            A ``SafetyTransform`` of the built layer (its model pre-trained or loaded).

        Raises:
            ValueError: ``model="none"`` (no layer), or a setting ``build_safety_layer`` refuses.
        """
        if model == "none":
            raise ValueError("SafetyTransform.from_env needs a safety model; model='none' builds no layer")
        layer, _ = build_safety_layer(env, model=model, **build_kwargs)
        return cls(layer)

    # -------------------------------------------------------------------------------------------------- step
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        # ``tensordict`` is TransformedEnv's shallow copy of the step input: writing here changes what the base
        # env receives, not what the caller (a collector) keeps.
        mu, state, constraint = (tensordict.get(key, None) for key in (ACTION, STATE, CONSTRAINT))
        if mu is None and self.missing_tolerance:
            return tensordict
        for key, value in ((ACTION, mu), (STATE, state), (CONSTRAINT, constraint)):
            if value is None:
                raise ValueError(f"SafetyTransform reads {key} from the step's input; step from the tensordict "
                                 "a reset or previous step returned")
        action, _, infeasible = self.layer.correct(mu, state, constraint, multipliers=False)
        # the diagnostics ride along to _step, which gets this same tensordict: no state on the transform
        tensordict.set(ACTION, action)
        tensordict.set(EXECUTED_KEYS[0], action)
        tensordict.set(EXECUTED_KEYS[1], (action - mu).norm(dim=-1, keepdim=True))
        tensordict.set(EXECUTED_KEYS[2], infeasible.unsqueeze(-1))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in EXECUTED_KEYS:
            next_tensordict.set(key, tensordict.get(key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # zeros for every env; on a partial reset EnvBase.reset keeps the running envs' values from the input
        return tensordict_reset.set(EXECUTED, self._executed_spec().zero())

    # ------------------------------------------------------------------------------------------------- specs
    def _executed_spec(self) -> Composite:
        """The ``("agents", "executed")`` spec ``(*B, N)``, from the parent env's action spec (built once)."""
        spec = self.__dict__.get("_executed")
        if spec is None:
            spec = self.__dict__["_executed"] = self._check(self.parent)
        return spec

    def _check(self, env: EnvBase) -> Composite:
        """Check the layer against ``env``'s contract sizes and build the spec of the keys written."""
        sizes = check_safe_env(env)
        model = self.layer.model
        expected = {"N": (sizes.n_agents, model.n_agents), "K": (sizes.n_signals, model.n_signals),
                    "S": (sizes.state_dim, getattr(model, "state_dim", sizes.state_dim)),
                    "A": (sizes.action_dim, getattr(model, "action_dim", sizes.action_dim))}
        wrong = [f"{k}={layer} (env: {env_k})" for k, (env_k, layer) in expected.items() if env_k != layer]
        if wrong:
            name = type(getattr(env, "base_env", env)).__name__
            raise ValueError(f"the safety layer does not fit {name}'s specs: the layer has {', '.join(wrong)}")
        action = env.full_action_spec[ACTION]
        shape, one = action.shape, (*action.shape[:-1], 1)
        return Composite(
            action=Unbounded(shape, dtype=action.dtype, device=action.device),  # zeros after a reset: no bounds
            correction=Unbounded(one, dtype=action.dtype, device=action.device),
            infeasible=Categorical(2, one, dtype=torch.bool, device=action.device),
            shape=shape[:-1], device=action.device,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the ``("agents", "executed")`` node to the parent's observation spec (checked and built afresh).

        Args:
            observation_spec: the parent env's observation spec, changed in place.

        Returns:
            ``observation_spec`` with ``("agents", "executed", "action" | "correction" | "infeasible")``
                ``(*B, N, A)``, ``(*B, N, 1)`` and ``(*B, N, 1)`` bool.

        Raises:
            ValueError: the layer does not fit the env's sizes, or the env breaks the contract.
        """
        self.__dict__.pop("_executed", None)  # the parent's specs may have changed since the last build
        observation_spec[EXECUTED] = self._executed_spec().clone()
        return observation_spec

    def empty_cache(self) -> None:
        """Drop the built spec of the written keys with TorchRL's cached specs (rebuilt on the next use)."""
        self.__dict__.pop("_executed", None)
        super().empty_cache()

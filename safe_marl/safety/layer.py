"""The safety layer as a TensorDict module: ``actor -> exploration noise -> SafetyLayer -> env``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from safe_marl.compat import child
from safe_marl.safety.model import ConstraintModel
from safe_marl.safety.projection import _closed_form, _exact
from safe_marl.safety.tensors import action_bounds
from safe_marl.validation import all_finite, require_real

SOLVERS = ("closed_form", "exact")
AGENTS = "agents"


def check_inputs(mu: Tensor, state: Tensor, constraint: Tensor) -> None:
    """Raise ``ValueError`` naming the first non-finite input of a safety layer.

    Args:
        mu: the proposals ``(*B, N, A)``.
        state: the states ``(*B, N, S)``.
        constraint: the signals ``(*B, N, K)``.

    Raises:
        ValueError: one of them holds a NaN or an infinity (the first such is named).
    """
    for name, x in (("action", mu), ("state", state), ("constraint", constraint)):
        if not all_finite(x):
            raise ValueError(f"safety layer got a non-finite ('agents', {name!r}); inputs must be finite")


class SafetyLayer(TensorDictModuleBase):
    """Correct each agent's proposed action with a learned linear safety-signal model.

    With ``g, g^R = model(s)`` and the observed signals ``c(s)``, every agent solves

        a* = argmin_a ||a - mu||^2 / 2   s.t.   c_k(s) + g_k^T a [+ g^R_k^T a^R] <= 0  for all k

    ``closed_form`` (thesis eq. 2.8-2.9) keeps only the most violated constraint; its result is clipped to the
    action bounds (the env clips anyway, so the stored action is the executed one). ``exact`` solves the QP
    with the bounds ``low <= a <= high`` exactly and falls back to the least-violating action where it is
    infeasible. For ``rgsm`` the rivals' actions ``a^R`` start as their (clipped) proposals and ``iterations``
    simultaneous rounds re-correct every agent given the rivals' current corrected actions.

    Reads ``("agents", "action")`` ``(*B, N, A)``, ``("agents", "state")`` ``(*B, N, S)`` (the arena: ``A = 2``,
    ``S = 4``) and ``("agents", "constraint")`` ``(*B, N, K)``; writes the corrected ``("agents", "action")``, the
    proposal ``("agents", "action_proposed")``, and ``("agents", "safety", ...)``: ``multiplier`` ``(*B, N, K)``,
    ``correction`` ``||a* - mu||`` ``(*B, N, 1)`` and ``infeasible`` ``(*B, N, 1)`` bool.

    With ``margin > 0`` every row is tightened to ``c_k(s) + g_k^T a [+ g^R_k^T a^R] <= -margin``: a model that is
    exact to first order puts a corrected action on the boundary ``c = 0``, where its error decides the sign, so
    a layer without margin grazes its rows.

    Args:
        model: the constraint model (its gradients are not trained through this layer).
        solver: ``"closed_form"`` or ``"exact"``.
        iterations: rounds of the rival-gnostic update (``rgsm`` only; 1 otherwise).
        low, high: action bounds: floats (every dim), or ``(A,)`` per dim.
        margin: how far inside each row the correction aims (``>= 0``, in the signals' units).

    Raises:
        ValueError: an unknown ``solver``; ``iterations`` not an integer ``>= 1``, or ``> 1`` for a model other
            than ``rgsm``; non-finite bounds, ``low > high``, or per-dim bounds of another size than the model's
            ``A``; a negative or non-finite ``margin``.
    """

    def __init__(
        self,
        model: ConstraintModel,
        solver: str = "closed_form",
        iterations: int = 1,
        low: float = -1.0,
        high: float = 1.0,
        margin: float = 0.0,
    ):
        super().__init__()
        if solver not in SOLVERS:
            raise ValueError(f"unknown safety solver {solver!r}; allowed: {', '.join(map(repr, SOLVERS))}")
        if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
            raise ValueError(f"safety.iterations must be an integer >= 1, got {iterations!r}")
        if model.kind != "rgsm" and iterations != 1:
            raise ValueError(f"safety.iterations={iterations} needs model 'rgsm' (got {model.kind!r}); use 1")
        self.model, self.solver, self.iterations = model, solver, iterations
        low, high = action_bounds(low, high)
        if isinstance(low, Tensor):  # per-dim bounds (A,): buffers, so that .to(device) moves them
            dims = getattr(model, "action_dim", low.numel())
            if low.numel() != dims:
                raise ValueError(f"per-dim action bounds of {low.numel()} dims for a model of {dims}-D actions")
            self.register_buffer("low", low, persistent=False)
            self.register_buffer("high", high, persistent=False)
        else:
            self.low, self.high = low, high
        self.margin = require_real("safety.margin", margin, 0.0)
        self.in_keys = [(AGENTS, "action"), (AGENTS, "state"), (AGENTS, "constraint")]
        self.out_keys = [
            (AGENTS, "action"), (AGENTS, "action_proposed"),
            (AGENTS, "safety", "multiplier"), (AGENTS, "safety", "correction"), (AGENTS, "safety", "infeasible"),
        ]

    def correct(self, mu: Tensor, state: Tensor, constraint: Tensor, check: bool = True, multipliers: bool = True
                ) -> tuple[Tensor, Tensor | None, Tensor]:
        """The batched correction behind :meth:`forward`.

        Args:
            mu: the proposed actions ``(*B, N, A)``.
            state: the agents' states ``(*B, N, S)``, what the model reads.
            constraint: the observed signals ``c(s)`` ``(*B, N, K)``.
            check: raise on non-finite inputs; ``False`` skips the check for callers whose inputs are an env's
                outputs and whose env checks the corrected action (the lean step path).
            multipliers: ``False`` returns ``None`` for the multipliers of the closed form (for callers that
                drop them; the exact solver's come with its solution anyway).

        Returns:
            ``(action, multiplier, infeasible)``: the corrected actions ``(*B, N, A)`` inside the bounds, the
                rows' multipliers ``(*B, N, K)`` (``None`` for the closed form with ``multipliers=False``), and
                ``(*B, N)`` bool, where the exact solver found no action meeting every row (always ``False`` for the
                closed form).

        Raises:
            ValueError: with ``check``, a non-finite ``mu``, ``state`` or ``constraint``; from the model, states
                of another shape than ``(*B, N, S)``.
        """
        if check:
            check_inputs(mu, state, constraint)
        model = child(self, "model")  # skips Module.__getattr__'s lookups (scripts/bench_micro.py)
        if torch.is_grad_enabled():
            with torch.no_grad():  # the layer acts on the actions; the model is fitted by pre-training only
                g, g_rival = model(state)
        else:  # already without gradients (the lean step path runs in inference mode)
            g, g_rival = model(state)
        action = mu
        if self.margin:  # skipped at 0: the rows are then exactly the observed signals' (no rounding of c + 0)
            constraint = constraint + self.margin
        rounds = self.iterations if g_rival is not None else 1
        for _ in range(rounds):
            c = constraint
            if g_rival is not None:
                rivals = model.rival_actions(action.clamp(self.low, self.high))
                c = c + (g_rival @ rivals.unsqueeze(-1)).squeeze(-1)
            action, multiplier, infeasible = self._solve(mu, g, c, multipliers)
        return action, multiplier, infeasible

    def _solve(self, mu: Tensor, g: Tensor, c: Tensor, multipliers: bool = True
               ) -> tuple[Tensor, Tensor | None, Tensor]:
        if self.solver == "closed_form":
            action, multiplier = _closed_form(mu, g, c, multipliers=multipliers)  # the inputs are checked above
            return action.clamp(self.low, self.high), multiplier, c.new_zeros(c.shape[:-1], dtype=torch.bool)
        result = _exact(mu, g, c, low=self.low, high=self.high)
        return result.action, result.multiplier, ~result.feasible

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Correct ``tensordict``'s proposal in place (:meth:`correct`, inputs checked).

        Args:
            tensordict: holds ``("agents", "action")`` ``(*B, N, A)``, ``("agents", "state")`` and
                ``("agents", "constraint")``.

        Returns:
            The same tensordict with the corrected ``("agents", "action")``, ``("agents", "action_proposed")``
                and ``("agents", "safety", ...)``: ``multiplier`` ``(*B, N, K)``, ``correction`` ``(*B, N, 1)``,
                ``infeasible`` ``(*B, N, 1)`` bool.

        Raises:
            ValueError: a non-finite input (:meth:`correct`).
        """
        mu = tensordict.get((AGENTS, "action"))
        action, multiplier, infeasible = self.correct(
            mu, tensordict.get((AGENTS, "state")), tensordict.get((AGENTS, "constraint"))
        )
        tensordict.set((AGENTS, "action_proposed"), mu)
        tensordict.set((AGENTS, "action"), action)
        tensordict.set((AGENTS, "safety", "multiplier"), multiplier)
        tensordict.set((AGENTS, "safety", "correction"), (action - mu).norm(dim=-1, keepdim=True))
        tensordict.set((AGENTS, "safety", "infeasible"), infeasible.unsqueeze(-1))
        return tensordict

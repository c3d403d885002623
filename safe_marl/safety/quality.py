"""How good a pre-trained constraint model is, measured against the arena's exact signal gradients.

The arena's dynamics are known, so the true ``g*`` (and ``g*^R``) of every signal is known
(:func:`~safe_marl.safety.analytic.exact_signal_gradients`). On fresh uniform-random transitions, per signal ``k``:

- ``sign_accuracy``: share of the components where ``g*`` is nonzero whose sign the model gets right;
- ``cosine``: mean over agent-steps of ``cos(g, g*)``;
- ``relative_error``: mean over agent-steps of ``||g - g*|| / ||g*||``;

all on the model's whole output: ``g`` for ``rasm``/``rsgsm``, ``(g, g^R)`` for ``rgsm`` (so a box row's
spurious rival gradient, whose exact value is 0, lowers its cosine). For ``rgsm`` ``rival_sign_accuracy`` and
``rival_cosine`` give the rival part alone (NaN on box rows, whose exact ``g*^R`` is 0). Beside the model's MSE of
the next-step signal prediction stand three references on the same data:

- ``exact_mse``: the exact linearisation ``c + g*^T a + g*^R^T a^R`` (nonzero only where a separation sign flips);
- ``best_mse``: the exact linearisation with only the terms this kind uses (``rasm``/``rsgsm`` do not see the
  rivals' actions, so their best is ``c + g*^T a``; for ``rgsm`` it is ``exact_mse``);
- ``zero_mse``: ``g = 0``, i.e. predicting ``c(s') = c(s)``.

**Convergence.** A head is *identifiable* when its ``g*`` is a function of the model's input: every box row, and
the separation rows of ``rsgsm`` and ``rgsm``. ``rasm``'s separation rows depend on the rival's position, which it
does not see: they are reported but never flagged. An identifiable head *converged* when
``sign_accuracy >= 0.99`` and ``cosine >= 0.95`` (:data:`SIGN_ACCURACY_MIN`, :data:`COSINE_MIN`): a head below
either gets the direction of its constraint wrong on a share of states that the safety layer would notice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDictBase
from torch import Tensor

from safe_marl.safety.analytic import exact_signal_gradients
from safe_marl.safety.model import ConstraintModel

SIGN_ACCURACY_MIN = 0.99
COSINE_MIN = 0.95
N_BOX_SIGNALS = 4
PREFIX = "safety/quality"


@dataclass(frozen=True)
class ModelQuality:
    """Per-signal quality of a constraint model, each field a list over the ``K`` signals (see the module doc).

    Attributes:
        kind: the model's kind (``rasm``, ``rsgsm``, ``rgsm``).
        sign_accuracy: share of the nonzero exact gradient components whose sign the model gets right.
        cosine: mean ``cos(g, g*)`` over the agent-steps where ``g*`` is nonzero.
        relative_error: mean ``||g - g*|| / ||g*||`` over the same agent-steps. Each of the three is NaN for a
            signal whose ``g*`` is zero on every agent-step.
        mse: the model's MSE of the next-step signal prediction.
        exact_mse: the exact linearisation's MSE.
        best_mse: the MSE of the exact linearisation with only the terms this kind uses.
        zero_mse: the MSE of predicting ``c(s') = c(s)``.
        identifiable: whether each head's ``g*`` is a function of the model's input.
        converged: identifiable and ``sign_accuracy >= 0.99`` and ``cosine >= 0.95``.
        rival_sign_accuracy: ``sign_accuracy`` of the rival part ``g^R`` alone (NaN on box rows); ``None`` for
            models without rival gradients.
        rival_cosine: ``cosine`` of the rival part alone, as ``rival_sign_accuracy``.
    """

    kind: str
    sign_accuracy: list[float]
    cosine: list[float]
    relative_error: list[float]
    mse: list[float]
    exact_mse: list[float]
    best_mse: list[float]
    zero_mse: list[float]
    identifiable: list[bool]
    converged: list[bool]
    rival_sign_accuracy: list[float] | None = None
    rival_cosine: list[float] | None = None

    @property
    def unconverged(self) -> list[int]:
        """The indices ``k`` of the identifiable heads that did not converge."""
        return [k for k, (i, c) in enumerate(zip(self.identifiable, self.converged)) if i and not c]

    def metrics(self) -> dict[str, float]:
        """The quality as one metrics record.

        Returns:
            ``safety/quality/<field>/signal_<k>`` for every defined (not NaN) number,
                ``safety/quality/converged/signal_<k>`` (1 or 0) for identifiable heads, and
                ``safety/quality/unconverged_heads`` (their count), as floats.
        """
        out: dict[str, float] = {}
        for f in fields(self):
            values = getattr(self, f.name)
            if f.name in ("kind", "identifiable", "converged") or values is None:
                continue
            out.update({f"{PREFIX}/{f.name}/signal_{k}": v for k, v in enumerate(values) if not math.isnan(v)})
        for k, (ident, conv) in enumerate(zip(self.identifiable, self.converged)):
            if ident:
                out[f"{PREFIX}/converged/signal_{k}"] = float(conv)
        out[f"{PREFIX}/unconverged_heads"] = float(len(self.unconverged))
        return out


def _agreement(g: Tensor, g_star: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-signal sign accuracy, mean cosine and mean relative error of ``g`` ``(T, N, K, D)`` vs ``g_star``.

    Rows where ``g_star`` is 0 count for none of the three (NaN where a signal has no such row).
    """
    nonzero = g_star != 0
    right = (torch.sign(g) == torch.sign(g_star)) & nonzero
    sign_accuracy = right.sum(dim=(0, 1, 3)) / nonzero.sum(dim=(0, 1, 3))  # (K,), NaN where all zero
    norm_star = g_star.norm(dim=-1)  # (T, N, K)
    valid = norm_star > 0
    cos = (g * g_star).sum(-1) / (g.norm(dim=-1) * norm_star).clamp_min(torch.finfo(g.dtype).tiny)
    rel = (g - g_star).norm(dim=-1) / norm_star.clamp_min(torch.finfo(g.dtype).tiny)
    count = valid.sum(dim=(0, 1))
    return sign_accuracy, (cos * valid).sum(dim=(0, 1)) / count, (rel * valid).sum(dim=(0, 1)) / count


def gradient_quality(model: ConstraintModel, data: TensorDictBase, dt: float) -> ModelQuality:
    """Compare ``model`` with the arena's exact gradients on uniform-random transitions ``data``.

    Args:
        model: a trained constraint model (an :class:`~safe_marl.safety.model.ConstraintModel`).
        data: TensorDict ``(T,)`` from :func:`~safe_marl.safety.pretrain.collect_transitions`: ``state``
            ``(T, N, 4)``, ``constraint`` and ``next_constraint`` ``(T, N, K)``, ``action`` ``(T, N, 2)``.
        dt: the arena's integration step.

    Returns:
        The per-signal :class:`ModelQuality`. The model is evaluated without gradients, in eval mode, and left in
            the mode it had.
    """
    state, c, c_next, action = data["state"], data["constraint"], data["next_constraint"], data["action"]

    def mse(pred: Tensor) -> list[float]:
        return (pred - c_next).square().mean(dim=(0, 1)).tolist()

    was_training = model.training
    model.eval()
    with torch.no_grad():
        g, g_rival = model(state)
        g_star, g_rival_star = exact_signal_gradients(state[..., :2], dt)
        rival_action = model.rival_actions(action)
        own = (g_star @ action.unsqueeze(-1)).squeeze(-1)
        rival = (g_rival_star @ rival_action.unsqueeze(-1)).squeeze(-1)
        uses_rivals = g_rival is not None
        full = torch.cat((g, g_rival), -1) if uses_rivals else g
        full_star = torch.cat((g_star, g_rival_star), -1) if uses_rivals else g_star
        sign_accuracy, cosine, relative_error = _agreement(full, full_star)
        rival_sign = rival_cos = None
        if uses_rivals:
            rs, rc, _ = _agreement(g_rival, g_rival_star)
            rival_sign, rival_cos = rs.tolist(), rc.tolist()
        best = c + own + rival if uses_rivals else c + own
        quality_mse = mse(model.predict(state, c, action))
    model.train(was_training)
    k = g.shape[-2]
    identifiable = [j < N_BOX_SIGNALS or model.kind != "rasm" for j in range(k)]
    converged = [
        ident and s >= SIGN_ACCURACY_MIN and cs >= COSINE_MIN
        for ident, s, cs in zip(identifiable, sign_accuracy.tolist(), cosine.tolist())
    ]
    return ModelQuality(
        kind=model.kind, sign_accuracy=sign_accuracy.tolist(), cosine=cosine.tolist(),
        relative_error=relative_error.tolist(), mse=quality_mse, exact_mse=mse(c + own + rival),
        best_mse=mse(best), zero_mse=mse(c), identifiable=identifiable, converged=converged,
        rival_sign_accuracy=rival_sign, rival_cosine=rival_cos,
    )

"""Forward and backward passes of the stacked MLPs by hand, for the fused update's hot path.

The networks are small (a 128x128 layer at most) and the batch is 256, so an autograd update spends about as
long building and walking its graph (~500 ATen calls) as in the matmuls. Written out, one update is ~100
calls: per layer a ``baddbmm`` forward, and in the backward ``dW = x^T g`` (``bmm``), ``db = sum_batch g``,
``dx = g W^T`` (``bmm``) and the ReLU mask (``threshold_backward``), with nothing computed that the update does
not read (no weight gradients through the critic in the actor step, no input gradient at the first layer).
``tests/test_algorithms.py`` checks the result against autograd on :mod:`~safe_marl.algorithms.update`'s
losses and against TorchRL's ``DDPGLoss``.

Layout as in :mod:`~safe_marl.algorithms.nets`: ``params = [w_0, b_0, ...]`` with ``w_l (N, in, out)`` and
``b_l (N, 1, out)``; activations agent-major ``(N, M, f)``. Call under ``torch.no_grad()``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def forward(params: Sequence[Tensor], x: Tensor, tanh_out: bool) -> list[Tensor]:
    """The activations ``[x, h_1, .., h_L]``: ReLU hidden layers, the output ``tanh`` or linear.

    The critic's block mask is not applied: its off-diagonal blocks are exactly zero as long as their
    gradient is masked (the caller multiplies ``dw_0`` by it).
    """
    acts, last = [x], len(params) // 2 - 1
    for i in range(last + 1):
        y = torch.baddbmm(params[2 * i + 1], acts[-1], params[2 * i])
        acts.append(y.relu_() if i < last else (y.tanh_() if tanh_out else y))
    return acts


def backward(params: Sequence[Tensor], acts: Sequence[Tensor], grad: Tensor, out: Sequence[Tensor] | None = None,
             input_rows: slice | None = None) -> Tensor | None:
    """Gradients from ``grad``, the loss's gradient with respect to the last layer's pre-activation.

    Args:
        params, acts: the network and its :func:`forward` activations.
        grad: ``(N, M, out)``.
        out: tensors shaped like ``params`` that receive ``[dw_0, db_0, ...]`` (none: no weight gradients).
        input_rows: also return the gradient with respect to these input features, ``(N, M, len)``.

    Returns:
        the input gradient, or ``None`` without ``input_rows``.
    """
    for i in range(len(params) // 2 - 1, -1, -1):
        if out is not None:
            torch.bmm(acts[i].transpose(1, 2), grad, out=out[2 * i])
            torch.sum(grad, 1, keepdim=True, out=out[2 * i + 1])
        if i > 0:
            grad = torch.ops.aten.threshold_backward(torch.bmm(grad, params[2 * i].transpose(1, 2)), acts[i], 0)
    if input_rows is None:
        return None
    return torch.bmm(grad, params[0][:, input_rows].transpose(1, 2))

"""One fused Adam step without ``Optimizer.step``'s per-call Python (hooks, grouping, state checks).

``torch.optim.Adam(fused=True).step()`` ends in two kernels: ``_foreach_add_`` on the step counters and
``_fused_adam_``. Around them it spends several times the kernels' own time on the learner's flat buffers
(profiler hooks, ``_init_group``, grouping by device and dtype; ``python scripts/bench_micro.py``), and the
learner calls it twice per update. :func:`adam_step` calls the two kernels directly on the optimiser's own state, so the optimiser stays the
one source of truth (its ``state_dict``, ``load_state_dict`` and ``param_groups`` keep working) and the result
is bitwise ``optimiser.step()``'s (``tests/test_adam.py`` holds the two equal). Anything the direct call does
not cover (no state yet, AMSGrad, ``maximize``, ``differentiable``, decoupled weight decay, several groups, tensor
learning rates, a torch without the kernel) goes through ``optimiser.step()``.
"""

from __future__ import annotations

import torch

_KERNEL = getattr(torch, "_fused_adam_", None)


def adam_step(optimiser: torch.optim.Adam) -> None:
    """``optimiser.step()`` for a fused Adam, by its two kernels where it can (module docstring)."""
    groups = optimiser.param_groups
    group = groups[0]
    params = group["params"]
    states = [optimiser.state.get(p) for p in params]
    if (_KERNEL is None or len(groups) > 1 or not all(states) or any(p.grad is None for p in params)
            or not group.get("fused") or group["amsgrad"] or group["maximize"] or group.get("differentiable")
            or isinstance(group["lr"], torch.Tensor) or group.get("decoupled_weight_decay", False)):
        optimiser.step()
        return
    steps = [s["step"] for s in states]
    beta1, beta2 = group["betas"]
    torch._foreach_add_(steps, 1)
    _KERNEL(params, [p.grad for p in params], [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states],
            [], steps, amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
            eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)


def load_own_state(optimiser: torch.optim.Optimizer, state: dict) -> None:
    """``optimiser.load_state_dict(state)`` with copies of its tensors.

    torch's ``Optimizer.load_state_dict`` keeps the very tensors it is given when their dtype and device already
    match: loading another learner's live ``state_dict()`` would share its Adam moments and step counts.
    """
    optimiser.load_state_dict(state)
    for param_state in optimiser.state.values():
        for name, value in param_state.items():
            if isinstance(value, torch.Tensor):
                param_state[name] = value.clone()

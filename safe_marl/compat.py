"""The private corners of torch and tensordict that the hot paths use, each behind one function here.

Each function calls a private API that is measurably cheaper than the public one on the step path
(``python scripts/bench_micro.py``) and falls back to the public one when a release removes it;
``tests/test_compat.py`` holds every private call to the public one's result, so a release that changes a
private API's meaning fails that test loudly instead of a run silently.

One is not about speed: TorchRL's ``Collector`` keeps the step that its next iteration starts from (the carried
observation and flags) in ``_carrier``, which its ``state_dict`` leaves out ("runtime environment state is not
generally serializable"); an exact checkpoint of ``collector=torchrl`` reads and writes it here
(``tests/test_torchrl_stack.py`` holds the resumed run to the unbroken one).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor, nn

_NEW_UNSAFE = getattr(TensorDict, "_new_unsafe", None)


def unchecked_tensordict(source: dict, batch_size: torch.Size, device: torch.device | str | None = None
                         ) -> TensorDict:
    """``TensorDict(source, batch_size, device)`` without its checks of the leaves' shapes and devices (the
    caller guarantees them): ``TensorDict._new_unsafe`` where tensordict has it."""
    if _NEW_UNSAFE is not None:
        return _NEW_UNSAFE(source, batch_size=batch_size, device=device)
    return TensorDict(source, batch_size=batch_size, device=device)


def child(module: nn.Module, name: str) -> nn.Module:
    """``module.<name>`` for a submodule, read off ``_modules`` (skips ``Module.__getattr__``'s lookups)."""
    modules = getattr(module, "_modules", None)
    return modules[name] if isinstance(modules, dict) and name in modules else getattr(module, name)


def buffer(module: nn.Module, name: str) -> Tensor:
    """``module.<name>`` for a registered buffer, read off ``_buffers``."""
    buffers = getattr(module, "_buffers", None)
    return buffers[name] if isinstance(buffers, dict) and name in buffers else getattr(module, name)


def own_parameters(module: nn.Module) -> list[Tensor]:
    """The module's own parameters (not its children's) in registration order: ``parameters(recurse=False)``."""
    params = getattr(module, "_parameters", None)
    if isinstance(params, dict):
        return [p for p in params.values() if p is not None]
    return list(module.parameters(recurse=False))


def collector_carrier(collector) -> TensorDict:
    """A copy of what a TorchRL ``Collector``'s next iteration starts from (``_carrier``, ``(*env batch)``)."""
    carrier = getattr(collector, "_carrier", None)
    if not isinstance(carrier, TensorDict):
        raise TypeError(f"this TorchRL version's {type(collector).__name__} keeps no _carrier TensorDict: "
                           "collector=torchrl cannot checkpoint exactly; use collector=sync")
    return carrier.clone()


def load_collector_carrier(collector, carrier: TensorDict) -> None:
    """Write a saved :func:`collector_carrier` back into the collector, in place."""
    live = getattr(collector, "_carrier", None)
    if not isinstance(live, TensorDict) or live.batch_size != carrier.batch_size:
        raise ValueError(f"checkpoint carrier {tuple(carrier.batch_size)} does not fit this collector's env batch")
    live.update(carrier, inplace=True)

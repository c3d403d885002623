"""TorchRL's ``step`` and ``step_and_maybe_reset`` without their per-step checks, for envs whose output is exact.

``EnvBase.step`` re-checks the input's batch size, looks for partial steps and a preset ``"next"``, reshapes
rewards and completes the done keys against the spec (``_step_proc_data``) on every call; ``maybe_reset`` runs
the public ``reset`` (done-key completion, a check that nothing is done after the reset, and a TensorDict-wide
``where``). An env whose ``_step``/``_reset`` already return every key with the spec's shape and dtype needs
these checks once. :class:`FastStepMixin` runs TorchRL's own path on the first call of each method (so a
wrong output still fails loudly), then:

- ``step``: ``tensordict["next"] = self._step(tensordict)``;
- ``step_and_maybe_reset``: that step, TorchRL's ``step_mdp``, and where an env is done the env's
  ``reset_rows(done)``: it resets the envs where the root ``done`` ``(B, 1)`` is set, as ``_reset`` with that
  ``"_reset"`` mask would, and returns their indices ``(R,)`` and a dict of the reset's entries other than the
  done flags, under their nested keys, ``(R, ...)``. Those rows are written into the carried TensorDict and its
  done flags cleared there.

Inputs TorchRL treats specially (a partial ``"_step"`` mask, a preset ``"next"``, another batch size or device)
go through TorchRL's path. ``fast_step = False`` on an instance turns the mixin off (for benchmarks and tests).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase


class FastStepMixin:
    """Mix in before :class:`~torchrl.envs.EnvBase`: ``class MyEnv(FastStepMixin, EnvBase)``."""

    fast_step = True
    _fast_step_checked = False
    _fast_reset_checked = False

    def _fast_step_applies(self, tensordict: TensorDictBase) -> bool:
        return (self.fast_step and tensordict.batch_size == self.batch_size and tensordict.device == self.device
                and "_step" not in tensordict.keys() and "next" not in tensordict.keys())

    def step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not (self._fast_step_checked and self._fast_step_applies(tensordict)):
            out = super().step(tensordict)
            self._fast_step_checked = True
            return out
        tensordict.set("next", self._step(tensordict))
        return tensordict

    def step_and_maybe_reset(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        if not (self._fast_step_checked and self._fast_step_applies(tensordict)):
            return super().step_and_maybe_reset(tensordict)
        tensordict = self.step(tensordict)
        carried = self._step_mdp(tensordict)
        done = carried.get("done")
        if done.any():
            if self._fast_reset_checked:
                self._fast_merge_reset(carried, done)
            else:  # the first reset goes through TorchRL's checks
                carried = self.maybe_reset(carried)
                self._fast_reset_checked = True
        return tensordict, carried

    def _fast_merge_reset(self, carried: TensorDictBase, done: torch.Tensor) -> None:
        # Only the reset envs' rows are computed and written: every flag goes false there, and the reset's
        # other entries replace theirs. Out of place, since ``carried`` shares its tensors with the step's "next".
        rows, fresh = self.reset_rows(done)
        for key, value in fresh.items():
            carried.set(key, carried.get(key).index_put((rows,), value))
        for key in self.done_keys:  # TorchRL caches the list
            carried.set(key, carried.get(key).index_fill(0, rows, False))

"""The private torch/tensordict calls of safe_marl.compat give what the public API gives: a release that changes
one fails here, not silently in a run."""

import torch
from tensordict import TensorDict
from torch import nn

from safe_marl import compat


def test_unchecked_tensordict_is_the_checked_one():
    source = {"a": torch.rand(3, 2), "nested": {"b": torch.zeros(3, 2, 4, dtype=torch.bool)}}
    nested = compat.unchecked_tensordict({"b": source["nested"]["b"]}, torch.Size((3, 2)))
    fast = compat.unchecked_tensordict({"a": source["a"], "nested": nested}, torch.Size((3,)), "cpu")
    slow = TensorDict(source, batch_size=[3], device="cpu")
    assert fast.batch_size == slow.batch_size and fast.device == slow.device
    assert set(fast.keys(True, True)) == set(slow.keys(True, True))
    assert all(torch.equal(fast[k], slow[k]) for k in slow.keys(True, True))
    assert fast["a"] is source["a"]  # no copy: the point of skipping the checks


def test_module_lookups_are_the_attribute_ones():
    module = nn.Module()
    module.add_module("heads", nn.Linear(2, 3))
    module.register_buffer("rows", torch.arange(4))
    module.weight = nn.Parameter(torch.rand(2))
    module.bias = nn.Parameter(torch.rand(2))
    assert compat.child(module, "heads") is module.heads
    assert compat.buffer(module, "rows") is module.rows
    assert compat.own_parameters(module) == list(module.parameters(recurse=False))
    plist = nn.ParameterList([nn.Parameter(torch.rand(1)) for _ in range(3)])
    assert compat.own_parameters(plist) == list(plist.parameters())

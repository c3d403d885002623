"""The direct fused Adam step against ``torch.optim.Adam(fused=True).step()``, its oracle."""

import copy

import pytest
import torch

from safe_marl.algorithms.adam import adam_step


def _pair(lr=1e-3, **options):
    torch.manual_seed(0)
    w = torch.randn(300)
    a, b = w.clone().requires_grad_(), w.clone().requires_grad_()
    return (a, torch.optim.Adam([a], lr=lr, fused=True, **options)), (b, torch.optim.Adam([b], lr=lr, fused=True,
                                                                                          **options))


def _grad(p, seed):
    p.grad = torch.randn(p.shape, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("options", [{}, {"weight_decay": 0.01, "betas": (0.8, 0.95), "eps": 1e-6}])
def test_direct_step_is_bitwise_optimizer_step(options):
    (a, opt_a), (b, opt_b) = _pair(**options)
    for i in range(20):
        _grad(a, i), _grad(b, i)
        opt_a.step()
        adam_step(opt_b)
        assert torch.equal(a, b)
        assert torch.equal(opt_a.state[a]["exp_avg_sq"], opt_b.state[b]["exp_avg_sq"])
        assert opt_a.state[a]["step"].item() == opt_b.state[b]["step"].item() == i + 1


def test_direct_step_follows_the_optimizer_state_it_is_given():
    """A changed learning rate and a loaded state dict are read on the next step, as ``step()`` reads them."""
    (a, opt_a), (b, opt_b) = _pair()
    for i in range(3):
        _grad(a, i), _grad(b, i)
        opt_a.step(), adam_step(opt_b)
    saved = copy.deepcopy(opt_a.state_dict())
    for opt in (opt_a, opt_b):
        opt.param_groups[0]["lr"] = 5e-2
    for i in range(3, 6):
        _grad(a, i), _grad(b, i)
        opt_a.step(), adam_step(opt_b)
    assert torch.equal(a, b)
    with torch.no_grad():
        b.copy_(a)
    opt_a.load_state_dict(copy.deepcopy(saved)), opt_b.load_state_dict(copy.deepcopy(saved))
    for i in range(6, 9):
        _grad(a, i), _grad(b, i)
        opt_a.step(), adam_step(opt_b)
    assert torch.equal(a, b)
    assert opt_b.state[b]["step"].item() == 6


def test_what_the_direct_call_does_not_cover_goes_through_step():
    """AMSGrad (and a first step, before any state exists) run ``optimizer.step()`` itself."""
    (a, opt_a), (b, opt_b) = _pair(amsgrad=True)
    for i in range(4):
        _grad(a, i), _grad(b, i)
        opt_a.step(), adam_step(opt_b)
    assert torch.equal(a, b)
    assert "max_exp_avg_sq" in opt_b.state[b]

"""Constraint models: shapes, inputs per model kind, equivariance, pre-training quality, checkpoints."""

import pytest
import torch

from safe_marl.envs import ReachEnv
from safe_marl.safety import (
    ConstraintModel,
    HeadBank,
    PretrainSettings,
    evaluate_constraint_model,
    load_constraint_model,
    pretrain_constraint_model,
    save_constraint_model,
)


def test_headbank_matches_a_plain_loop_over_heads_and_groups():
    bank = HeadBank(n_heads=5, in_dim=7, out_dim=3, hidden=(10, 10), n_groups=2)
    z = torch.randn(2, 11, 7)
    out = bank(z)
    assert out.shape == (2, 11, 5, 3)
    for g in range(2):
        for h in range(5):
            x = z[g]
            for layer in range(3):
                x = x @ bank.weights[layer][g, h] + bank.biases[layer][g, h, 0]
                x = torch.relu(x) if layer < 2 else x
            torch.testing.assert_close(out[g, :, h], x)


def test_last_layer_initialised_small():
    bank = HeadBank(6, 4, 2)
    assert bank.weights[-1].abs().max() <= 3e-3 and bank.biases[-1].abs().max() <= 3e-3
    assert bank.weights[0].abs().max() > 3e-3


@pytest.mark.parametrize("kind, rival_dim", [("rasm", 0), ("rsgsm", 0), ("rgsm", 4)])
@pytest.mark.parametrize("shared", [True, False])
def test_output_shapes(kind, rival_dim, shared):
    model = ConstraintModel(kind, n_agents=3, n_signals=8, shared=shared)
    g, g_rival = model(torch.rand(5, 7, 3, 4))
    assert g.shape == (5, 7, 3, 8, 2)
    assert (g_rival is None) == (rival_dim == 0)
    if g_rival is not None:
        assert g_rival.shape == (5, 7, 3, 8, rival_dim)


def test_rasm_ignores_rivals_rsgsm_does_not():
    state = torch.rand(16, 2, 4)
    moved = state.clone()
    moved[:, 1] = torch.rand(16, 4)  # only agent 1 (agent 0's rival) changes
    rasm, rsgsm = ConstraintModel("rasm", 2, 6), ConstraintModel("rsgsm", 2, 6)
    assert torch.equal(rasm(state)[0][:, 0], rasm(moved)[0][:, 0])
    assert not torch.allclose(rsgsm(state)[0][:, 0], rsgsm(moved)[0][:, 0])


@pytest.mark.parametrize("kind", ["rasm", "rsgsm", "rgsm"])
def test_agent_permutation_equivariance_with_shared_heads(kind):
    model = ConstraintModel(kind, 2, 6, shared=True)
    state = torch.rand(32, 2, 4)
    swap = torch.tensor([1, 0])
    for a, b in zip(model(state), model(state[:, swap])):
        if a is not None:
            torch.testing.assert_close(a[:, swap], b)


def test_per_agent_heads_are_not_equivariant():
    model = ConstraintModel("rsgsm", 2, 6, shared=False)
    state = torch.rand(32, 2, 4)
    swap = torch.tensor([1, 0])
    assert not torch.allclose(model(state)[0][:, swap], model(state[:, swap])[0])


def test_rgsm_prediction_uses_rival_actions():
    model = ConstraintModel("rgsm", 2, 6)
    state, c = torch.rand(8, 2, 4), torch.rand(8, 2, 6)
    a = torch.rand(8, 2, 2)
    b = a.clone()
    b[:, 1] += 0.5
    pa, pb = model.predict(state, c, a), model.predict(state, c, b)
    g, g_rival = model(state)
    torch.testing.assert_close(pb[:, 0] - pa[:, 0], (g_rival[:, 0] @ torch.tensor([0.5, 0.5])))


def test_bad_model_arguments():
    with pytest.raises(ValueError, match="unknown safety model 'foo'; allowed: 'rasm', 'rsgsm', 'rgsm'"):
        ConstraintModel("foo", 2, 6)
    with pytest.raises(ValueError, match=r"states must have shape \(\*batch, 2, 4\)"):
        ConstraintModel("rasm", 2, 6)(torch.rand(3, 3, 4))


@pytest.fixture(scope="module")
def pretrained():
    torch.manual_seed(0)
    env = ReachEnv(n_agents=2, num_envs=50, seed=0)
    model = ConstraintModel("rsgsm", 2, env.params.n_signals)
    untrained = evaluate_constraint_model(model, env, 1500)
    log = pretrain_constraint_model(model, env, PretrainSettings(), progress=False)  # the thesis schedule
    return env, model, untrained, log


def test_pretraining_fits_next_step_signals(pretrained):
    env, model, untrained, log = pretrained
    assert len(log.train) == len(log.eval) == 10 and len(log.eval[0]) == 6
    fresh = evaluate_constraint_model(model, ReachEnv(n_agents=2, num_envs=50, seed=123), 3000)
    assert (fresh < 1e-3).all()
    # the box signals are exactly linear in the action: the fit must beat the untrained model by far
    assert (fresh[:4] < 0.05 * untrained[:4]).all()
    # separation signals depend on the rival's action too, which rsgsm cannot see: it cannot fit them exactly
    assert (fresh[4:] > 1e-5).all()


def test_checkpoint_round_trip_and_mismatch(pretrained, tmp_path):
    env, model, _, log = pretrained
    path = save_constraint_model(model, tmp_path / "sub" / "model.pt", log)
    fresh = ConstraintModel("rsgsm", 2, 6)
    loaded_log = load_constraint_model(fresh, path)
    state = torch.rand(4, 2, 4)
    torch.testing.assert_close(fresh(state)[0], model(state)[0])
    assert loaded_log.eval == log.eval
    with pytest.raises(ValueError, match=r"made for another model: kind='rsgsm' \(expected 'rasm'\)"):
        load_constraint_model(ConstraintModel("rasm", 2, 6), path)
    with pytest.raises(ValueError, match=r"n_agents=2 \(expected 3\)"):
        load_constraint_model(ConstraintModel("rsgsm", 3, 8), path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_constraint_model(fresh, tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="is not a safe_marl constraint model"):
        load_constraint_model(fresh, junk)


@pytest.mark.parametrize(
    "kwargs, match",
    [(dict(epochs=-1), "epochs must be an integer >= 0"), (dict(batch_size=0), "batch_size must be"),
     (dict(lr=0.0), "lr must be > 0"), (dict(steps_per_epoch=0), "steps_per_epoch must be")],
)
def test_bad_pretrain_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PretrainSettings(**kwargs)

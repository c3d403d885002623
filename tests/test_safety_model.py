"""Constraint models: shapes, inputs per model kind, equivariance, pre-training quality, checkpoints."""

import re

import pytest
import torch
from torch import nn

from safe_marl.envs import ReachEnv
from safe_marl.safety import (
    ConstraintModel,
    HeadBank,
    PretrainSettings,
    collect_transitions,
    evaluate_constraint_model,
    load_constraint_model,
    pretrain_constraint_model,
    save_constraint_model,
)
from safe_marl.safety.pretrain import _batches, collector_transitions, with_post_step_positions

ACTION = ("agents", "action")


@pytest.mark.parametrize("num_envs, steps, arena", [(1, 700, {}), (20, 6000, {}), (7, 500, {"clip_actions": False}),
                                                    (3, 400, {"terminate_on": ("boundary", "collision"),
                                                              "reset_zero_step": True})])
def test_collect_transitions_equals_torchrl_collector(num_envs, steps, arena):
    """The lean collection gives TorchRL's collector's data exactly (episodes end and envs reset on the way), and
    leaves both random streams (torch's global one and the env's) where the collector leaves them."""
    data = {}
    for name, collect in (("lean", collect_transitions), ("torchrl", collector_transitions)):
        torch.manual_seed(5)
        env = ReachEnv(n_agents=2, num_envs=num_envs, seed=3, max_steps=60, **arena)
        data[name] = collect(env, steps)
        data[name + "_rng"] = (torch.get_rng_state(), env._rng.get_state())
    lean, oracle = data["lean"], data["torchrl"]
    assert lean.batch_size == oracle.batch_size == torch.Size([-(-steps // num_envs) * num_envs])
    for key in oracle.keys():
        assert torch.equal(lean[key], oracle[key]), key
    assert not lean["state"].is_inference() and (oracle["state"][1:] != oracle["next_state"][:-1]).any()  # resets
    assert all(torch.equal(a, b) for a, b in zip(data["lean_rng"], data["torchrl_rng"]))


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


def test_headbank_inference_cache_follows_every_parameter_change():
    """Without gradients the bank reuses its block matrices; an optimiser step, a load or a dtype move must show."""
    bank = HeadBank(n_heads=4, in_dim=3, out_dim=2, hidden=(6,))
    z = torch.randn(1, 9, 3)
    fresh = lambda: bank(z.to(bank.weights[0].dtype))  # noqa: E731  (with gradients: no cache)
    with torch.no_grad():
        assert torch.equal(bank(z), fresh()) and torch.equal(bank(z), fresh())  # the second call is the cached one
        before = bank(z).clone()
        optimiser = torch.optim.SGD(bank.parameters(), lr=0.1)
    bank(z).square().sum().backward()
    optimiser.step()  # in place: bumps the versions
    with torch.no_grad():
        stepped = bank(z)
        assert not torch.equal(stepped, before) and torch.equal(stepped, fresh())
        bank.load_state_dict(HeadBank(n_heads=4, in_dim=3, out_dim=2, hidden=(6,)).state_dict())
        loaded = bank(z)
        assert not torch.equal(loaded, stepped) and torch.equal(loaded, fresh())
        bank.double()
        assert bank(z.double()).dtype == torch.float64 and torch.equal(bank(z.double()), fresh())


def test_headbank_inference_cache_sees_writes_that_bump_no_version():
    """``p.data`` writes (a hand-made polyak step), a ``p.data`` swap and a swapped Parameter all show at once."""
    bank = HeadBank(n_heads=4, in_dim=3, out_dim=2, hidden=(6,))
    z = torch.randn(1, 9, 3)
    fresh = lambda: bank(z)  # noqa: E731  (with gradients: no cache)
    with torch.no_grad():
        cached = bank(z).clone()
        assert torch.equal(bank(z), cached)
        for layer in (0, 1):
            version = bank.weights[layer]._version
            bank.weights[layer].data.mul_(3)
            assert bank.weights[layer]._version == version  # what the cache cannot rely on
            out = bank(z)
            assert not torch.equal(out, cached) and torch.equal(out, fresh())
            cached = out.clone()
        bank.biases[1].data = bank.biases[1].data + 1.0
        out = bank(z)
        assert not torch.equal(out, cached) and torch.equal(out, fresh())
        bank.weights[0] = nn.Parameter(bank.weights[0].detach() * 2)
        swapped = bank(z)
        assert not torch.equal(swapped, out) and torch.equal(swapped, fresh())
        bank.invalidate()
        assert torch.equal(bank(z), swapped)


def test_constraint_model_output_follows_a_data_write():
    model = ConstraintModel("rgsm", n_agents=2, n_signals=3).eval()
    state = torch.randn(5, 2, 4)
    with torch.inference_mode():
        g, g_rival = model(state)
        model(state)  # cached
        for p in model.parameters():
            p.data.mul_(3)
        g3, g3_rival = model(state)
    expected, expected_rival = model(state)  # with gradients: no cache
    assert not torch.equal(g3, g) and not torch.equal(g3_rival, g_rival)
    assert torch.equal(g3, expected) and torch.equal(g3_rival, expected_rival)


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
     (dict(lr=0.0), "lr must be a finite number > 0, got 0.0"), (dict(steps_per_epoch=0), "steps_per_epoch must be"),
     (dict(lr=float("inf")), "lr must be a finite number > 0, got inf"),
     (dict(lr=float("nan")), "lr must be a finite number > 0, got nan"),
     (dict(shuffle="no"), "shuffle must be true or false"),
     (dict(batch_unit="row"), "unknown safety.pretrain.batch_unit 'row'; allowed: 'env_step', 'agent_step'"),
     (dict(optimiser="sgd"), "unknown safety.pretrain.optimiser 'sgd'; allowed: 'joint', 'per_signal'"),
     (dict(quality_steps=-1), "quality_steps must be an integer >= 0")],
)
def test_bad_pretrain_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PretrainSettings(**kwargs)


@pytest.mark.parametrize("hidden", [[0], [-4], [10, 0], [2.5], [True], 10])
def test_bad_hidden_sizes(hidden):
    with pytest.raises(ValueError, match=r"safety.hidden must be a list of positive integers, got " + re.escape(str(hidden))):
        ConstraintModel("rasm", 2, 6, hidden=hidden)


def test_no_hidden_layer_is_a_linear_map():
    model = ConstraintModel("rsgsm", 2, 6, hidden=[])
    state = torch.rand(5, 2, 4)
    assert model(state)[0].shape == (5, 2, 6, 2) and len(model.heads.weights) == 1


# --- DESIGN §6 row 9: the original code's init of the constraint model -------------------------------------
def test_default_init_is_unchanged():
    torch.manual_seed(3)
    bank = HeadBank(6, 4, 2, hidden=(10, 10), n_groups=2)
    torch.manual_seed(3)
    for layer, (fan_in, fan_out) in enumerate([(4, 10), (10, 10), (10, 2)]):  # the draws before the switch existed
        bound = 3e-3 if layer == 2 else fan_in ** -0.5
        w = torch.empty(2, 6, fan_in, fan_out).uniform_(-bound, bound)
        b = torch.empty(2, 6, 1, fan_out).uniform_(-bound, bound)
        assert torch.equal(bank.weights[layer], w) and torch.equal(bank.biases[layer], b)


def test_thesis_code_init():
    bank = ConstraintModel("rsgsm", 2, 6, init="thesis_code").heads
    first, second, last = bank.weights
    assert first.min() >= 0 and second.min() >= 0 and 0.4 < first.mean() < 0.6  # U(0, 1), not centred
    assert last.abs().max() <= 3e-3
    for b, fan_in in zip(bank.biases, (8, 10, 10)):  # PyTorch's default U(±1/sqrt(fan_in)), the last one too
        assert b.abs().max() <= fan_in ** -0.5 and b.abs().max() > 0.5 * fan_in ** -0.5
    with pytest.raises(ValueError, match="unknown safety.init 'odd'; allowed: 'default', 'thesis_code'"):
        HeadBank(6, 4, 2, init="odd")


# --- DESIGN §6 row 10: positions-only inputs ------------------------------------------------------------------
def test_positions_inputs():
    state = torch.rand(16, 2, 4)
    faster = state.clone()
    faster[..., 2:] = torch.rand(16, 2, 2)  # velocities only
    rasm, rsgsm = ConstraintModel("rasm", 2, 6, inputs="positions"), ConstraintModel("rsgsm", 2, 6, inputs="positions")
    torch.testing.assert_close(rasm.inputs(state), state[..., :2])  # RASM: x_i alone
    torch.testing.assert_close(rsgsm.inputs(state)[:, 0], state[:, [0, 1], :2].flatten(-2))  # (x_i, x_rival)
    assert rasm.heads.weights[0].shape[-2] == 2 and rsgsm.heads.weights[0].shape[-2] == 4
    for model in (rasm, rsgsm):
        assert torch.equal(model(state)[0], model(faster)[0])
    assert not torch.equal(ConstraintModel("rsgsm", 2, 6)(state)[0], ConstraintModel("rsgsm", 2, 6)(faster)[0])
    with pytest.raises(ValueError, match="unknown safety.inputs 'velocity'; allowed: 'state', 'positions'"):
        ConstraintModel("rasm", 2, 6, inputs="velocity")


def test_checkpoint_records_inputs(tmp_path):
    path = save_constraint_model(ConstraintModel("rsgsm", 2, 6, inputs="positions"), tmp_path / "m.pt")
    with pytest.raises(ValueError, match=r"inputs='positions' \(expected 'state'\)"):
        load_constraint_model(ConstraintModel("rsgsm", 2, 6), path)
    legacy = torch.load(path, weights_only=True)
    legacy["config"].pop("inputs")
    legacy["state_dict"] = ConstraintModel("rsgsm", 2, 6).state_dict()
    torch.save(legacy, tmp_path / "old.pt")  # written before safety.inputs existed: full states
    load_constraint_model(ConstraintModel("rsgsm", 2, 6), tmp_path / "old.pt")


# --- DESIGN §6 row 11: the original code's pre-training data ------------------------------------------------
@pytest.fixture(scope="module")
def one_env_data():
    torch.manual_seed(0)
    return collect_transitions(ReachEnv(n_agents=2, num_envs=1, seed=0, backend="torch"), 600)


def test_unshuffled_agent_batches_run_in_collection_order(one_env_data):
    data = one_env_data
    settings = PretrainSettings(shuffle=False, batch_unit="agent_step", num_envs=1)
    rng = torch.get_rng_state()
    batches = list(_batches(data, settings, n_agents=2))
    assert torch.equal(rng, torch.get_rng_state())  # no shuffle drawn
    assert [len(agent) for _, agent in batches] == [256, 256, 256, 256, 176]  # 600 steps x 2 agents
    rows = torch.cat([batch["state"][torch.arange(len(agent)), agent] for batch, agent in batches])
    torch.testing.assert_close(rows, data["state"].flatten(0, 1))  # time-major: (t0, a0), (t0, a1), (t1, a0), ...
    steps = list(_batches(data, PretrainSettings(shuffle=False), n_agents=2))
    assert all(agent is None for _, agent in steps)
    torch.testing.assert_close(torch.cat([b["state"] for b, _ in steps]), data["state"])
    shuffled = torch.cat([b["state"] for b, _ in _batches(data, PretrainSettings(), n_agents=2)])
    assert not torch.equal(shuffled, data["state"])


def test_one_adam_on_the_summed_loss_is_one_adam_per_signal():
    torch.manual_seed(0)
    bank = HeadBank(3, 4, 2, hidden=(5,))
    singles = [HeadBank(1, 4, 2, hidden=(5,)) for _ in range(3)]
    mean_bank = HeadBank(3, 4, 2, hidden=(5,))
    with torch.no_grad():
        for k, single in enumerate(singles):
            for mine, theirs in zip([*single.weights, *single.biases], [*bank.weights, *bank.biases]):
                mine.copy_(theirs[:, k : k + 1])
        for mine, theirs in zip(mean_bank.parameters(), bank.parameters()):
            mine.copy_(theirs)
    joint, mean = torch.optim.Adam(bank.parameters(), lr=1e-3), torch.optim.Adam(mean_bank.parameters(), lr=1e-3)
    per_signal = [torch.optim.Adam(s.parameters(), lr=1e-3) for s in singles]
    for _ in range(30):
        z, target = torch.randn(1, 64, 4), 1e-4 * torch.randn(1, 64, 3, 2)  # losses as small as the signals'
        joint.zero_grad()
        (bank(z) - target).square().mean(dim=(0, 1, 3)).sum().backward()
        joint.step()
        mean.zero_grad()
        (mean_bank(z) - target).square().mean(dim=(0, 1, 3)).mean().backward()
        mean.step()
        for k, (single, opt) in enumerate(zip(singles, per_signal)):
            opt.zero_grad()
            (single(z)[:, :, 0] - target[:, :, k]).square().mean().backward()
            opt.step()
    for k, single in enumerate(singles):
        for mine, theirs in zip([*single.weights, *single.biases], [*bank.weights, *bank.biases]):
            torch.testing.assert_close(mine, theirs[:, k : k + 1], rtol=1e-5, atol=1e-7)
    # the mean loss is not the same optimiser: its gradients are K times smaller, against the same Adam eps
    assert (bank.weights[0] - mean_bank.weights[0]).abs().max() > 1e-4


def test_code_schedule_trains():
    torch.manual_seed(0)
    env = ReachEnv(n_agents=2, num_envs=1, seed=0, backend="torch")
    settings = PretrainSettings(epochs=2, steps_per_epoch=600, eval_steps=300, num_envs=1, shuffle=False,
                                batch_unit="agent_step", optimiser="per_signal")
    model = ConstraintModel("rsgsm", 2, 6, inputs="positions", init="thesis_code")
    before = evaluate_constraint_model(model, env, 600)
    log = pretrain_constraint_model(model, env, settings, progress=False)
    assert len(log.train) == 2 and (evaluate_constraint_model(model, env, 600)[:4] < before[:4]).all()


# --- DESIGN §6 row 8: pre-training inputs hold the post-step positions ----------------------------------------
def test_post_step_positions(one_env_data):
    data = one_env_data
    moved = data["state"][..., :2] + 0.01 * data["action"]
    torch.testing.assert_close(data["next_state"][..., :2], moved)  # next_state really is the next step's
    bugged = with_post_step_positions(data)
    assert torch.equal(bugged["state"][..., :2], data["next_state"][..., :2])
    assert torch.equal(bugged["state"][..., 2:], data["state"][..., 2:])
    assert torch.equal(data["state"], one_env_data["state"])  # the input is left alone
    env = ReachEnv(n_agents=2, num_envs=10, seed=0, backend="torch")
    model = ConstraintModel("rsgsm", 2, 6)
    assert not torch.equal(evaluate_constraint_model(model, env, 100, post_step_positions=True),
                           evaluate_constraint_model(model, env, 100))
    logs = []
    for flag in (False, True):
        torch.manual_seed(0)
        env = ReachEnv(n_agents=2, num_envs=10, seed=0, backend="torch")
        settings = PretrainSettings(epochs=1, steps_per_epoch=500, eval_steps=100, post_step_positions=flag)
        logs.append(pretrain_constraint_model(ConstraintModel("rsgsm", 2, 6), env, settings, progress=False))
    assert logs[0].train != logs[1].train


def test_progress_label(monkeypatch):
    import safe_marl.safety.pretrain as pretrain

    seen, real = [], pretrain.progress_bar
    monkeypatch.setattr(pretrain, "progress_bar",
                        lambda it, desc, **kw: seen.append(desc) or real(it, desc=desc, enabled=False))
    env = ReachEnv(n_agents=1, num_envs=10, seed=0)
    settings = PretrainSettings(epochs=1, steps_per_epoch=100, eval_steps=100, num_envs=10)
    pretrain_constraint_model(ConstraintModel("rasm", 1, 4), env, settings, label="dalal")
    pretrain_constraint_model(ConstraintModel("rasm", 1, 4), env, settings)
    assert seen == ["pre-training dalal", "pre-training rasm"]

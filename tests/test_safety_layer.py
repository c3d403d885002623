"""The safety layer as a policy module: correction semantics, keys, rival gnosis, collectors, configs."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.modules import AdditiveGaussianModule

from safe_marl.envs import ReachEnv
from safe_marl.envs.geometry import rival_index
from safe_marl.safety import AnalyticSignalModel, ConstraintModel, PretrainSettings, SafetyLayer, build_safety_layer
from safe_marl.safety.projection import exact_correction

CONF = Path(__file__).resolve().parents[1] / "conf"
TINY = PretrainSettings(epochs=1, steps_per_epoch=300, eval_steps=100, num_envs=10)


def inputs(batch=(64,), n=2, k=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {"agents": {
            "action": torch.rand(*batch, n, 2, generator=g) * 2 - 1,
            "state": torch.rand(*batch, n, 4, generator=g),
            "constraint": torch.rand(*batch, n, k, generator=g) * 0.02 - 0.015,
        }},
        batch_size=batch,
    )
    return td


class FixedModel(ConstraintModel):
    """A constraint model with a chosen g (and g^R), to test the layer's maths in isolation."""

    def __init__(self, kind, g, g_rival=None):
        super().__init__(kind, g.shape[-3], g.shape[-2])
        self.g, self.g_rival = g, g_rival

    def forward(self, state):
        return self.g.expand(*state.shape[:-2], *self.g.shape), (
            None if self.g_rival is None else self.g_rival.expand(*state.shape[:-2], *self.g_rival.shape)
        )


@pytest.mark.parametrize("solver", ["closed_form", "exact"])
def test_safe_proposals_pass_unchanged_and_keys_are_written(solver):
    td = inputs()
    td["agents", "constraint"] = -torch.ones(64, 2, 6)  # far from every constraint
    td["agents", "action"] = td["agents", "action"] * 0.5
    mu = td["agents", "action"].clone()
    out = SafetyLayer(ConstraintModel("rsgsm", 2, 6), solver)(td)
    torch.testing.assert_close(out["agents", "action"], mu)
    torch.testing.assert_close(out["agents", "action_proposed"], mu)
    assert out["agents", "safety", "multiplier"].shape == (64, 2, 6)
    assert (out["agents", "safety", "correction"] == 0).all()
    assert not out["agents", "safety", "infeasible"].any()


def test_closed_form_projects_onto_the_violated_plane():
    g = torch.zeros(1, 4, 2)
    g[0, 0] = torch.tensor([-0.01, 0.0])  # box signal 0.1 - x: moving left raises it
    layer = SafetyLayer(FixedModel("rasm", g), "closed_form")
    td = inputs(n=1, k=4)
    td["agents", "constraint"] = torch.tensor([[0.004, -0.5, -0.5, -0.5]]).expand(64, 1, 4).clone()
    td["agents", "action"] = torch.full((64, 1, 2), -0.2)
    out = layer(td)
    a = out["agents", "action"]
    torch.testing.assert_close(0.004 + a[..., 0] * -0.01, torch.zeros(64, 1), atol=1e-6, rtol=0)  # on the plane
    torch.testing.assert_close(a[..., 1], torch.full((64, 1), -0.2))  # moved along g only
    # lambda = (g.mu + c) / g.g = (0.002 + 0.004) / 1e-4
    torch.testing.assert_close(out["agents", "safety", "multiplier"][..., 0], torch.full((64, 1), 60.0))


class PerRowModel(FixedModel):
    """:class:`FixedModel` with one g (and g^R) per batch row: ``(B, N, K, .)``, returned as they are."""

    def forward(self, state):
        return self.g, self.g_rival


def _closed_form_one(mu, g, c):
    """Thesis eq. 2.8-2.9 for one agent: ``mu (2,)``, ``g (K, 2)``, ``c (K,)``; clipped to the bounds."""
    gg = (g * g).sum(-1)
    lam = torch.where(gg > 1e-8, ((g @ mu + c).clamp_min(0) / gg.clamp_min(1e-8)), 0.0)
    k = int(lam.argmax())
    return (mu - lam[k] * g[k]).clamp(-1.0, 1.0)


def _exact_one(mu, g, c):
    return exact_correction(mu[None], g[None], c[None]).action[0]


def loop_rgsm(mu, g, g_rival, constraint, rounds, solve):
    """RGSM^n by plain loops: round r corrects every agent given its rivals' round r-1 corrections (round 0: the
    clipped proposals), each rival's action in :func:`rival_index` order."""
    n = mu.shape[-2]
    rivals = rival_index(n).tolist()
    out = torch.empty_like(mu)
    for b in range(mu.shape[0]):
        previous = [mu[b, j].clamp(-1.0, 1.0) for j in range(n)]
        for _ in range(rounds):
            previous = [solve(mu[b, i], g[b, i], constraint[b, i]
                              + g_rival[b, i] @ torch.cat([previous[j] for j in rivals[i]])) for i in range(n)]
        out[b] = torch.stack(previous)
    return out


@pytest.mark.parametrize("solver", ["closed_form", "exact"])
def test_a_margin_aims_inside_the_rows(solver):
    """``margin = m`` puts the corrected action on ``c + g^T a = -m`` where the row is active; ``m = 0`` is the
    layer without margin, bit for bit."""
    g = torch.zeros(1, 4, 2)
    g[0, 0] = torch.tensor([-0.01, 0.0])
    td = inputs(n=1, k=4)
    td["agents", "constraint"] = torch.tensor([[0.004, -0.5, -0.5, -0.5]]).expand(64, 1, 4).clone()
    td["agents", "action"] = torch.full((64, 1, 2), -0.2)
    plain = SafetyLayer(FixedModel("rasm", g), solver)(td.clone())["agents", "action"]
    assert torch.equal(SafetyLayer(FixedModel("rasm", g), solver, margin=0.0)(td.clone())["agents", "action"], plain)
    a = SafetyLayer(FixedModel("rasm", g), solver, margin=0.001)(td.clone())["agents", "action"]
    torch.testing.assert_close(0.004 + a[..., 0] * -0.01, torch.full((64, 1), -0.001), atol=1e-6, rtol=0)
    assert (a[..., 0] > plain[..., 0]).all()  # further from the wall than without margin
    with pytest.raises(ValueError, match=r"safety.margin must be a finite number >= 0, got -1"):
        SafetyLayer(FixedModel("rasm", g), solver, margin=-1)


@pytest.mark.parametrize("solver", ["closed_form", "exact"])
def test_rgsm_rounds_read_the_previous_rounds_corrections(solver):
    """The batched RGSM^n against :func:`loop_rgsm`, on cases where every round moves the answer."""
    gen = torch.Generator().manual_seed(3)
    batch, n, k = 32, 3, 6
    g = torch.randn(batch, n, k, 2, generator=gen) * 0.02
    g_rival = torch.randn(batch, n, k, 2 * (n - 1), generator=gen) * 0.02
    constraint = torch.rand(batch, n, k, generator=gen) * 0.02 - 0.012
    mu = torch.rand(batch, n, 2, generator=gen) * 2 - 1
    state = torch.zeros(batch, n, 4)
    solve = _closed_form_one if solver == "closed_form" else _exact_one
    outs = []
    for rounds in (1, 2, 3):
        layer = SafetyLayer(PerRowModel("rgsm", g, g_rival), solver, iterations=rounds)
        outs.append(layer.correct(mu, state, constraint)[0])
        torch.testing.assert_close(outs[-1], loop_rgsm(mu, g, g_rival, constraint, rounds, solve),
                                   rtol=1e-5, atol=1e-6)
    # every extra round changes some agents' actions: a round that read the proposals again would not
    assert (outs[1] - outs[0]).abs().amax() > 1e-3 and (outs[2] - outs[1]).abs().amax() > 1e-4


@pytest.mark.parametrize("solver", ["closed_form", "exact"])
@pytest.mark.parametrize("kind", ["rasm", "rsgsm", "rgsm"])
def test_batch_invariance(solver, kind):
    layer = SafetyLayer(ConstraintModel(kind, 2, 6), solver, iterations=2 if kind == "rgsm" else 1)
    td = inputs(batch=(5, 7))
    whole = layer(td.clone())["agents", "action"]
    rows = torch.stack([torch.stack([layer(td[i, j].clone())["agents", "action"] for j in range(7)]) for i in range(5)])
    torch.testing.assert_close(whole, rows)


@pytest.mark.parametrize("kind", ["rasm", "rsgsm", "rgsm"])
def test_agent_swap_equivariance(kind):
    layer = SafetyLayer(ConstraintModel(kind, 2, 6), "exact", iterations=2 if kind == "rgsm" else 1)
    td = inputs()
    swap = torch.tensor([1, 0])
    out = layer(td.clone())["agents", "action"]
    swapped = td.clone()
    for key in ("action", "state", "constraint"):
        swapped["agents", key] = td["agents", key][:, swap]
    torch.testing.assert_close(layer(swapped)["agents", "action"], out[:, swap])


def test_rgsm_uses_rival_actions_and_rsgsm_does_not():
    g = torch.zeros(2, 6, 2)
    g[:, 4] = torch.tensor([0.01, 0.0])  # separation along x: moving right closes the gap
    g_rival = torch.zeros(2, 6, 2)
    g_rival[:, 4] = torch.tensor([0.01, 0.0])  # and so does the rival moving right
    td = inputs()
    td["agents", "constraint"] = torch.full((64, 2, 6), -0.5)
    td["agents", "constraint"][..., 4] = -0.001
    td["agents", "action"] = torch.tensor([[0.2, 0.0], [0.1, 0.0]]).expand(64, 2, 2).clone()
    other = td.clone()
    other["agents", "action"][:, 1, 0] = -0.9  # only the rival's proposal changes
    for kind, rival in (("rgsm", g_rival), ("rsgsm", None)):
        layer = SafetyLayer(FixedModel(kind, g, rival), "closed_form", iterations=3 if rival is not None else 1)
        a0 = layer(td.clone())["agents", "action"][:, 0]
        b0 = layer(other.clone())["agents", "action"][:, 0]
        if kind == "rgsm":
            assert not torch.allclose(a0, b0)
            # rival moving away (-0.9 with g^R > 0 lowers c): agent 0 keeps its proposal
            torch.testing.assert_close(b0, torch.tensor([0.2, 0.0]).expand(64, 2))
        else:
            torch.testing.assert_close(a0, b0)


def test_exact_solver_counts_infeasible_states():
    g = torch.zeros(1, 4, 2)
    g[0, 0] = torch.tensor([0.01, 0.0])
    g[0, 1] = torch.tensor([-0.01, 0.0])
    td = inputs(n=1, k=4)
    td["agents", "constraint"] = torch.tensor([[0.02, 0.02, -1.0, -1.0]]).expand(64, 1, 4).clone()
    out = SafetyLayer(FixedModel("rasm", g), "exact")(td)
    assert out["agents", "safety", "infeasible"].all()
    assert (out["agents", "action"].abs() <= 1).all()


@pytest.mark.parametrize("key", ["action", "state", "constraint"])
def test_non_finite_input_raises(key):
    td = inputs()
    td["agents", key][3, 1, 0] = float("nan")
    with pytest.raises(ValueError, match=f"non-finite \\('agents', '{key}'\\)"):
        SafetyLayer(ConstraintModel("rsgsm", 2, 6))(td)


def test_bad_layer_arguments():
    model = ConstraintModel("rsgsm", 2, 6)
    with pytest.raises(ValueError, match="unknown safety solver 'qp'; allowed: 'closed_form', 'exact'"):
        SafetyLayer(model, "qp")
    with pytest.raises(ValueError, match="safety.iterations must be an integer >= 1, got -1"):
        SafetyLayer(ConstraintModel("rgsm", 2, 6), iterations=-1)
    with pytest.raises(ValueError, match="needs model 'rgsm'"):
        SafetyLayer(model, iterations=3)


@pytest.mark.parametrize("solver", ["closed_form", "exact"])
def test_in_a_collector_the_env_executes_the_corrected_action(solver):
    torch.manual_seed(0)
    env = ReachEnv(n_agents=2, num_envs=8, seed=0)
    layer, _ = build_safety_layer(env, "rgsm", solver, iterations=2, pretrain=TINY, progress=False)
    actor = TensorDictModule(lambda obs: torch.tanh(obs[..., :2] * 3), in_keys=[("agents", "observation")],
                             out_keys=[("agents", "action")])
    noise = AdditiveGaussianModule(spec=env.full_action_spec_unbatched["agents", "action"],
                                   action_key=("agents", "action"), sigma_init=0.5, sigma_end=0.5)
    policy = TensorDictSequential(actor, noise, layer)
    collector = Collector(env, policy, frames_per_batch=400, total_frames=400, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    act, proposed = batch["agents", "action"], batch["agents", "action_proposed"]
    moved = (batch["next", "agents", "state"][..., :2] - batch["agents", "state"][..., :2]) / env.params.dt
    live = ~batch["next", "done"].squeeze(-1)  # skip steps whose next state was reset
    torch.testing.assert_close(moved[live], act[live].clamp(-1, 1), atol=1e-4, rtol=0)
    corrected = (batch["agents", "safety", "correction"].squeeze(-1) > 1e-3) & live.unsqueeze(-1)
    assert corrected.any() and not torch.allclose(act[corrected], proposed[corrected])
    torch.testing.assert_close(moved[corrected], act[corrected].clamp(-1, 1), atol=1e-4, rtol=0)
    assert ((moved[corrected] - proposed[corrected].clamp(-1, 1)).abs() > 1e-3).any()


def test_build_none_and_checkpoint_reuse(tmp_path):
    env = ReachEnv(n_agents=2, num_envs=2, seed=0)
    assert build_safety_layer(env, "none") == (None, None)
    path = tmp_path / "rsgsm.pt"
    layer, log = build_safety_layer(env, "rsgsm", pretrain=TINY, save_to=path, progress=False)
    assert path.is_file() and log is not None
    reused, relog = build_safety_layer(env, "rsgsm", checkpoint=path, pretrain=TINY, progress=False)
    assert relog is None  # loaded, not trained again
    state = torch.rand(3, 2, 4)
    torch.testing.assert_close(reused.model(state)[0], layer.model(state)[0])
    tuned, tunelog = build_safety_layer(env, "rsgsm", checkpoint=path, finetune=True, pretrain=TINY, progress=False)
    assert tunelog is not None and not torch.allclose(tuned.model(state)[0], layer.model(state)[0])
    with pytest.raises(ValueError, match="made for another model"):
        build_safety_layer(env, "rgsm", checkpoint=path, progress=False)
    allowed = "'none', 'rasm', 'rsgsm', 'rgsm', 'joint'"
    with pytest.raises(ValueError, match=f"unknown safety model 'foo'; allowed: {allowed}"):
        build_safety_layer(env, "foo")
    with pytest.raises(ValueError, match="unknown signal model 'oracle'; allowed: 'learned', 'analytic'"):
        build_safety_layer(env, "rasm", signal_model="oracle")


@pytest.mark.parametrize("option", sorted(p.stem for p in (CONF / "safety").glob("*.yaml")))
def test_every_safety_config_builds(option):
    agents = 1 if option == "dalal" else 2
    overrides = [f"safety={option}", f"agents={agents}", "safety.pretrain.epochs=1",
                 "safety.pretrain.steps_per_epoch=100", "safety.pretrain.eval_steps=50"]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides if option != "none" else overrides[:2])
    env = instantiate(cfg.env)
    layer, _ = instantiate(cfg.safety)(env, progress=False)
    assert (layer is None) == (option == "none")
    if layer is not None:
        kind = {"dalal": "rasm", "joint": "rgsm", "joint_analytic": "rgsm"}.get(
            option, option.split("_")[0].rstrip("0123456789"))
        assert layer.model.kind == kind
        solver = "joint" if option.startswith("joint") else "exact" if option.endswith("_exact") else "closed_form"
        assert layer.solver == solver
        assert layer.iterations == (3 if option == "rgsm3" else 1)


@pytest.mark.parametrize("option", sorted(p.stem for p in (CONF / "safety").glob("*.yaml") if p.stem != "none"))
def test_every_safety_config_builds_with_the_analytic_signal_model(option, tmp_path):
    agents = 1 if option == "dalal" else 3
    overrides = [f"safety={option}", f"agents={agents}", "safety.signal_model=analytic"]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    env = instantiate(cfg.env, num_envs=4)
    layer, log = instantiate(cfg.safety)(env, save_to=tmp_path / "model.pt", progress=False)
    assert isinstance(layer.model, AnalyticSignalModel) and log is None and not (tmp_path / "model.pt").exists()
    td = env.reset()
    td["agents", "action"] = torch.rand(4, agents, 2) * 2 - 1
    out = layer(td)
    assert (out["agents", "action"].abs() <= 1).all()
    predicted = layer.model.predict(td["agents", "state"], td["agents", "constraint"], out["agents", "action"])
    feasible = ~out["agents", "safety", "infeasible"].squeeze(-1)
    if layer.solver in ("exact", "joint") and option not in ("rasm", "rsgsm", "rsgsm_exact", "dalal"):
        assert (predicted[feasible] <= 1e-5).all()  # the rows it solved for hold under the exact model


@pytest.mark.parametrize("layer_kind", ["closed_form", "exact", "joint"])
def test_per_dim_action_bounds(layer_kind):
    """Bounds that differ per dim (here x in [-0.2, 0.2], y in [-1, 1]): far from every row the layers return the
    proposal clipped dim by dim, and build_safety_layer takes them from an env's action spec."""
    from safe_marl.safety import JointSafetyLayer
    from toy_env import ToyReach

    low, high = torch.tensor([-0.2, -1.0]), torch.tensor([0.2, 1.0])
    td = inputs(n=2, k=6)
    td["agents", "constraint"] = -torch.ones(64, 2, 6)
    mu = td["agents", "action"].clone()
    if layer_kind == "joint":
        layer = JointSafetyLayer(ConstraintModel("rgsm", 2, 6), low=low, high=high)
    else:
        layer = SafetyLayer(ConstraintModel("rsgsm", 2, 6), layer_kind, low=low, high=high)
    torch.testing.assert_close(layer(td)["agents", "action"], torch.maximum(torch.minimum(mu, high), low))
    env = ToyReach(n_agents=2, action_dim=2, num_envs=4, action_bound=(0.2, 1.0))
    built, _ = build_safety_layer(env, model="joint" if layer_kind == "joint" else "rsgsm",
                                  solver="closed_form" if layer_kind == "joint" else layer_kind, pretrain=TINY,
                                  progress=False)
    reset = env.reset()
    proposal = torch.tensor([0.9, -0.9]).expand(4, 2, 2).clone()
    action, _, _ = built.correct(proposal, reset["agents", "state"], reset["agents", "constraint"])
    assert (action[..., 0].abs() <= 0.2 + 1e-6).all() and (action[..., 1].abs() <= 1 + 1e-6).all()

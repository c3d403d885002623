"""Constraint-model quality against the exact gradients: oracle, zero and negated models, flags, logging."""

import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from safe_marl.envs import ReachEnv
from safe_marl.safety import (
    ConstraintModel,
    PretrainLog,
    PretrainSettings,
    build_safety_layer,
    collect_transitions,
    gradient_quality,
    load_constraint_model,
    measure_quality,
    save_constraint_model,
)
from safe_marl.safety.analytic import AnalyticSignalModel

CONF = Path(__file__).resolve().parents[1] / "conf"


class Scaled(AnalyticSignalModel):
    """The exact model times ``scale`` (0: g = 0; -1: every sign wrong)."""

    def __init__(self, kind, n_agents, dt, scale):
        super().__init__(kind, n_agents, dt)
        self.scale = scale

    def forward(self, state):
        g, g_rival = super().forward(state)
        return self.scale * g, (None if g_rival is None else self.scale * g_rival)


@pytest.fixture(scope="module")
def data():
    torch.manual_seed(0)
    env = ReachEnv(n_agents=2, num_envs=20, seed=0)
    return env, collect_transitions(env, 2000)


@pytest.mark.parametrize("kind", ["rasm", "rsgsm", "rgsm"])
def test_exact_model_is_perfect(data, kind):
    env, batch = data
    q = gradient_quality(Scaled(kind, 2, env.params.dt, 1.0), batch, env.params.dt)
    assert q.sign_accuracy == [1.0] * 6 and q.relative_error == [0.0] * 6
    assert all(c == pytest.approx(1.0) for c in q.cosine)
    assert q.mse == q.best_mse
    # the exact linearisation is off only where a separation sign flips over the step: rarely, and never on boxes
    assert max(q.exact_mse) < 1e-12 < min(q.zero_mse)
    rival_terms = kind == "rgsm"
    assert (q.rival_sign_accuracy is not None) == rival_terms
    if rival_terms:
        assert all(math.isnan(v) for v in q.rival_sign_accuracy[:4]) and q.rival_sign_accuracy[4:] == [1.0, 1.0]
    else:  # blind to the rival's action: its best MSE is its share of the separation rows' variance
        assert q.best_mse[:4] == q.exact_mse[:4] and min(q.best_mse[4:]) > 0.3 * min(q.zero_mse[4:])
    assert q.identifiable == [True] * 4 + [kind != "rasm"] * 2
    assert q.unconverged == [] and q.converged == q.identifiable


def test_zero_and_negated_models_are_flagged(data):
    env, batch = data
    zero = gradient_quality(Scaled("rgsm", 2, env.params.dt, 0.0), batch, env.params.dt)
    assert zero.mse == zero.zero_mse and zero.sign_accuracy == [0.0] * 6 and zero.relative_error == [1.0] * 6
    assert zero.unconverged == list(range(6))
    flipped = gradient_quality(Scaled("rsgsm", 2, env.params.dt, -1.0), batch, env.params.dt)
    assert flipped.sign_accuracy == [0.0] * 6 and flipped.relative_error == [2.0] * 6
    assert all(c == pytest.approx(-1.0) for c in flipped.cosine) and flipped.unconverged == list(range(6))


def test_rasm_separation_heads_are_never_flagged(data):
    env, batch = data
    q = gradient_quality(Scaled("rasm", 2, env.params.dt, 0.0), batch, env.params.dt)
    assert q.unconverged == [0, 1, 2, 3]
    metrics = q.metrics()
    assert "safety/quality/converged/signal_4" not in metrics and metrics["safety/quality/converged/signal_0"] == 0.0


def test_metric_names(data):
    env, batch = data
    metrics = gradient_quality(Scaled("rgsm", 2, env.params.dt, 1.0), batch, env.params.dt).metrics()
    assert metrics["safety/quality/unconverged_heads"] == 0.0
    for name in ("sign_accuracy", "cosine", "relative_error", "mse", "exact_mse", "best_mse", "zero_mse", "converged"):
        assert {f"safety/quality/{name}/signal_{k}" for k in range(6)} <= metrics.keys()
    # the rival part is undefined on the box rows (exact g^R = 0): left out, not logged as NaN
    assert {k for k in metrics if "rival" in k} == {
        f"safety/quality/rival_{name}/signal_{k}" for name in ("sign_accuracy", "cosine") for k in (4, 5)
    }
    assert all(math.isfinite(v) for v in metrics.values())


def test_measuring_keeps_the_global_rng(data):
    env, _ = data
    model = ConstraintModel("rsgsm", 2, 6)
    state = torch.get_rng_state()
    measure_quality(model, env, 500)
    assert torch.equal(state, torch.get_rng_state())


def test_build_logs_quality_and_the_checkpoint_keeps_it(tmp_path):
    torch.manual_seed(0)
    env = ReachEnv(n_agents=2, num_envs=10, seed=0)
    settings = PretrainSettings(epochs=1, steps_per_epoch=1000, eval_steps=200, quality_steps=500, num_envs=10)
    layer, log = build_safety_layer(env, "rgsm", pretrain=settings, save_to=tmp_path / "m.pt", progress=False)
    assert log.quality is not None and log.quality.kind == "rgsm"
    assert log.metrics() == log.quality.metrics() and "safety/quality/unconverged_heads" in log.metrics()
    loaded = load_constraint_model(ConstraintModel("rgsm", 2, 6), tmp_path / "m.pt")
    assert loaded.quality.metrics() == log.quality.metrics()  # (== would compare NaN on the box rows)
    _, skipped = build_safety_layer(env, "rgsm", pretrain=PretrainSettings(epochs=1, steps_per_epoch=500,
                                                                        quality_steps=0), progress=False)
    assert skipped.quality is None and skipped.metrics() == {}
    path = save_constraint_model(layer.model, tmp_path / "old.pt", PretrainLog(train=[[1.0]], eval=[[1.0]]))
    assert load_constraint_model(ConstraintModel("rgsm", 2, 6), path).quality is None


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["rsgsm", "rgsm"])
def test_converged_preset_converges(kind):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"safety={kind}", "safety/pretrain=converged"])
    settings = instantiate(cfg.safety.pretrain)
    torch.manual_seed(0)
    _, log = build_safety_layer(ReachEnv(n_agents=2, num_envs=20, seed=0), kind, pretrain=settings, progress=False)
    assert log.quality.unconverged == [] and min(log.quality.sign_accuracy) >= 0.99

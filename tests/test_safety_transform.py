"""The safety layer as an env transform: true specs, the same executed action as the policy-module form, the
proposal kept in the data, and a collector run."""

import doctest

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs
from toy_env import ToyReach

import safe_marl.safety.transform
from safe_marl.envs import ReachEnv
from safe_marl.safety import PretrainSettings, SafetyTransform, build_safety_layer

ACTION, EXECUTED = ("agents", "action"), ("agents", "executed")
# a few hundred random steps; lr 1e-2 so that the toy's box rows are fitted well enough to be met
TINY = PretrainSettings(epochs=1, steps_per_epoch=200, eval_steps=20, batch_size=32, lr=1e-2, num_envs=20,
                        quality_steps=0)
STEPS = 12


def reach():  # dt 0.1: a constant push reaches the safe box's edge within STEPS
    return ReachEnv(n_agents=2, num_envs=4, seed=0, dt=0.1)


def toy():
    return ToyReach(n_agents=2, action_dim=3, num_envs=4, seed=0, dt=0.1)


# (env factory, build_safety_layer kwargs): both layer kinds, every model, 2-D and 3-D actions
CASES = {
    "reach-rsgsm": (reach, dict(model="rsgsm", signal_model="analytic")),
    "reach-rasm": (reach, dict(model="rasm", signal_model="analytic")),
    "reach-rgsm2": (reach, dict(model="rgsm", iterations=2, signal_model="analytic")),
    "reach-joint": (reach, dict(model="joint", signal_model="analytic")),
    "toy-rsgsm": (toy, dict(model="rsgsm", pretrain=TINY)),
    "toy-joint": (toy, dict(model="joint", pretrain=TINY)),
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    make_env, kwargs = CASES[request.param]
    layer, _ = build_safety_layer(make_env(), progress=False, **kwargs)
    return make_env, layer


def proposal(env) -> torch.Tensor:
    """``(N, A)``: even agents push along ``(1, 0.5, ...)``, odd ones the opposite way; the first axis reaches a
    wall first, so one row is active at a time there (the closed form meets only the most violated one)."""
    n, a = env.full_action_spec[ACTION].shape[-2:]
    sign = torch.where(torch.arange(n) % 2 == 0, 1.0, -1.0).view(n, 1)
    return sign * torch.tensor([1.0] + [0.5] * (a - 1))


def push(env) -> TensorDictModule:
    """A policy that proposes :func:`proposal` whatever it observes: it runs into the walls."""
    mu = proposal(env)
    return TensorDictModule(lambda obs: mu.expand(*obs.shape[:-1], mu.shape[-1]).clone(),
                            in_keys=[("agents", "observation")], out_keys=[ACTION])


def test_specs_are_true(case):
    make_env, layer = case
    env = TransformedEnv(make_env(), SafetyTransform(layer))
    check_env_specs(env)
    spec = env.full_observation_spec[EXECUTED]
    n, a = env.full_action_spec[ACTION].shape[-2:]
    assert spec["action"].shape == (4, n, a) and spec["correction"].shape == (4, n, 1)
    assert spec["infeasible"].dtype == torch.bool
    assert env.full_action_spec == make_env().full_action_spec  # the proposal lives in the same bounds
    reset = env.reset()
    assert not reset[(*EXECUTED, "correction")].any() and not reset[(*EXECUTED, "infeasible")].any()


def test_env_receives_what_the_policy_layer_writes(case):
    """Oracle: the same seeded env, once with the layer in the policy and once with the transform."""
    make_env, layer = case
    safe, plain = TransformedEnv(make_env(), SafetyTransform(layer)), make_env()
    received, base_step = [], safe.base_env._step
    safe.base_env._step = lambda td: received.append(td[ACTION].clone()) or base_step(td)
    with torch.no_grad():
        a = safe.rollout(STEPS, push(plain), break_when_any_done=False)
        b = plain.rollout(STEPS, TensorDictSequential(push(plain), layer), break_when_any_done=False)
    assert (b["agents", "safety", "correction"] > 1e-4).any()  # the layer did act
    torch.testing.assert_close(torch.stack(received, 1), b[ACTION])
    torch.testing.assert_close(a["next", *EXECUTED, "action"], b[ACTION])
    torch.testing.assert_close(a[ACTION], b["agents", "action_proposed"])
    torch.testing.assert_close(a["next", *EXECUTED, "correction"], b["agents", "safety", "correction"])
    assert torch.equal(a["next", *EXECUTED, "infeasible"], b["agents", "safety", "infeasible"])
    for key in ("state", "constraint"):
        torch.testing.assert_close(a["next", "agents", key], b["next", "agents", key])


def test_data_keep_the_proposal_and_publish_the_executed_action(case):
    make_env, layer = case
    env = TransformedEnv(make_env(), SafetyTransform(layer))
    with torch.no_grad():
        data = env.rollout(STEPS, push(env), break_when_any_done=False)
        mu, executed = data[ACTION], data["next", *EXECUTED, "action"]
        assert torch.equal(mu, proposal(env).expand_as(mu))  # the policy's output, not the correction
        own, _, _ = layer.correct(mu, data["agents", "state"], data["agents", "constraint"])
        torch.testing.assert_close(executed, own)
        corrected = (executed - mu).norm(dim=-1) > 1e-4
        torch.testing.assert_close(data["next", *EXECUTED, "correction"].squeeze(-1), (executed - mu).norm(dim=-1))
        # where the layer's own action meets its linearised rows, so does the executed one
        state, constraint = data["agents", "state"], data["agents", "constraint"]
        own_ok = layer.model.predict(state, constraint, own).amax(-1) <= 1e-5
        executed_ok = layer.model.predict(state, constraint, executed).amax(-1) <= 1e-5
        assert (corrected & own_ok).any() and bool(executed_ok[own_ok].all())


def test_collector_batch_has_the_keys(case):
    make_env, layer = case
    env = TransformedEnv(make_env(), SafetyTransform(layer))
    collector = Collector(env, push(env), frames_per_batch=24, total_frames=48, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[-1]
    n, a = env.full_action_spec[ACTION].shape[-2:]
    assert batch["next", *EXECUTED, "action"].shape == (*batch.shape, n, a)
    assert batch["next", *EXECUTED, "infeasible"].dtype == torch.bool
    assert torch.equal(batch[ACTION], proposal(env).expand_as(batch[ACTION]))
    with torch.no_grad():
        own, _, _ = layer.correct(batch[ACTION], batch["agents", "state"], batch["agents", "constraint"])
    torch.testing.assert_close(batch["next", *EXECUTED, "action"], own)


def test_bad_inputs_are_refused_in_one_line():
    with pytest.raises(ValueError, match="wraps a SafetyLayer or JointSafetyLayer, got Linear"):
        SafetyTransform(torch.nn.Linear(2, 2))
    layer, _ = build_safety_layer(reach(), model="rsgsm", signal_model="analytic")
    with pytest.raises(ValueError, match=r"does not fit ReachEnv's specs: the layer has N=2 \(env: 3\)"):
        TransformedEnv(ReachEnv(n_agents=3, num_envs=4), SafetyTransform(layer)).reset()
    with pytest.raises(ValueError, match="does not fit ToyReach's specs"):
        TransformedEnv(toy(), SafetyTransform(layer)).reset()
    env = TransformedEnv(reach(), SafetyTransform(layer))
    td = env.reset().exclude(("agents", "state"))
    td[ACTION] = torch.zeros(4, 2, 2)
    with pytest.raises(ValueError, match=r"reads \('agents', 'state'\) from the step's input"):
        env.step(td)
    with pytest.raises(ValueError, match="model='none' builds no layer"):
        SafetyTransform.from_env(reach(), model="none")


def test_from_env_builds_the_layer():
    transform = SafetyTransform.from_env(reach(), model="joint", signal_model="analytic")
    assert type(transform.layer).__name__ == "JointSafetyLayer"
    check_env_specs(TransformedEnv(reach(), transform))


def test_docstring_example_runs():
    result = doctest.testmod(safe_marl.safety.transform, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 5 and result.failed == 0


def test_the_lean_step_path_runs_the_transform():
    """StepPath takes the arena's fast ``step_tensors`` from the env's own class only: on a TransformedEnv (which
    forwards attributes to its base env) it steps through the transforms, so the arena gets the corrected action."""
    from safe_marl.stepping import StepPath

    make_env, kwargs = CASES["reach-rsgsm"]
    layer, _ = build_safety_layer(make_env(), progress=False, **kwargs)
    safe = TransformedEnv(make_env(), SafetyTransform(layer))
    received, base_step = [], safe.base_env._step
    safe.base_env._step = lambda td: received.append(td[ACTION].clone()) or base_step(td)
    mu = proposal(safe)
    path = StepPath(safe, lambda obs: mu.expand(*obs.shape[:-1], mu.shape[-1]).clone())
    path.reset()
    for _ in range(STEPS):
        step = path.step(explore=False)
    own, _, _ = layer.correct(step.proposal, step.state, step.constraint)
    assert len(received) == STEPS and not torch.equal(own, step.proposal)
    torch.testing.assert_close(received[-1], own)

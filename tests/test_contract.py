"""The safe env contract: check_safe_env reads what the layers need from any TorchRL multi-agent env's specs, and
names in one line each what an env lacks."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_marl.contract import SafeEnvError, rival_index
from safe_marl.envs import ReachEnv, check_safe_env
from toy_env import BREAKS, ToyReach


@pytest.mark.parametrize("kw", [{}, {"n_agents": 1}, {"n_agents": 4, "num_envs": 3}, {"clip_actions": False},
                                {"backend": "pybullet"}])
def test_the_arena_meets_the_contract_with_its_sizes_bounds_and_hard_box_rows(kw):
    env = ReachEnv(**kw)
    spec = check_safe_env(env)
    n = kw.get("n_agents", 2)
    bound = 1000.0 if kw.get("clip_actions") is False else 1.0  # unclipped: executed as given, declared +-1000
    assert (spec.n_agents, spec.state_dim, spec.n_signals, spec.action_dim) == (n, 4, 4 + 2 * (n - 1), 2)
    assert spec.low == (-bound, -bound) and spec.high == (bound, bound) and spec.scalar_bounds == (-bound, bound)
    assert spec.hard == (True,) * 4 + (False,) * (2 * (n - 1)) and spec.position_dim == 2
    low, high = spec.bounds()
    assert low.dtype == torch.float32 and low.shape == (2,) and bool((high == bound).all())


@pytest.mark.parametrize("action_dim,n_agents", [(1, 2), (3, 2), (3, 3), (5, 1)])
def test_an_env_that_is_not_the_arena_meets_it_with_its_own_sizes(action_dim, n_agents):
    env = ToyReach(n_agents=n_agents, action_dim=action_dim)
    check_env_specs(env)  # a well-formed TorchRL env first
    spec = check_safe_env(env)
    assert (spec.n_agents, spec.state_dim, spec.n_signals, spec.action_dim) == \
        (n_agents, 2 * action_dim, 2 * action_dim + n_agents - 1, action_dim)
    assert spec.low == (-1.0,) * action_dim and spec.position_dim == action_dim


EXPECTED = {
    "missing_state": "missing key ('agents', 'state') in the observation spec",
    "missing_constraint": "missing key ('agents', 'constraint') in the observation spec",
    "missing_cost": "missing key ('agents', 'cost') in the reward spec",
    "unbounded_action": "('agents', 'action') is unbounded",
    "cost_size": "('agents', 'cost') has size 2 per agent; expected 1",
    "agent_counts": "the agent counts differ: state has N=2, constraint has N=2, cost has N=3, action has N=2",
    "state_rank": "('agents', 'state') has shape (4, 2, 2, 3); expected (*batch=(4,), N, size)",
    "metadata_flags": "safety_metadata.hard has 1 flags; expected one per signal (K=7)",
    "metadata_type": "env.safety_metadata is a dict; expected safe_marl.contract.SafetyMetadata",
}


@pytest.mark.parametrize("breaks", BREAKS)
def test_a_broken_env_is_refused_with_one_line_naming_what_it_lacks(breaks):
    with pytest.raises(SafeEnvError) as info:
        check_safe_env(ToyReach(breaks=breaks))
    head, *lines = str(info.value).splitlines()
    assert head == "ToyReach does not meet the safe env contract (docs/env_contract.md):"
    assert len(lines) == 1 and lines[0].strip().startswith(EXPECTED[breaks]), lines


def test_every_problem_gets_its_line_and_another_group_key_is_read():
    class Two(ToyReach):  # two breaches at once
        def __init__(self):
            super().__init__(breaks="missing_cost")
            self.action_spec = ToyReach(breaks="unbounded_action").action_spec

    with pytest.raises(SafeEnvError) as info:
        check_safe_env(Two())
    assert len(str(info.value).splitlines()) == 3
    with pytest.raises(SafeEnvError, match=r"missing key \('robots', 'state'\)"):
        check_safe_env(ToyReach(), group="robots")


def test_rival_order_lists_every_other_agent_in_increasing_index():
    assert rival_index(3).tolist() == [[1, 2], [0, 2], [0, 1]]
    assert rival_index(1).shape == (1, 0)


# ------------------------------------------------------------------------------- the layers on another env
def _layer(env, model, epochs=2, **kw):
    from safe_marl.safety import PretrainSettings, build_safety_layer

    settings = PretrainSettings(epochs=epochs, steps_per_epoch=2000, eval_steps=200, quality_steps=0, lr=3e-3,
                                batch_size=32)
    return build_safety_layer(env, model=model, pretrain=settings, progress=False, **kw)


@pytest.mark.parametrize("model", ["rasm", "rsgsm", "rgsm", "joint"])
def test_every_layer_builds_and_corrects_on_an_env_with_three_d_actions(model):
    """Sizes from the specs (S = 6, A = 3, K = 8 for three agents of ToyReach): a step that would violate the
    box and the separation rows is corrected into one that violates them less, within the action bounds. The
    rival-blind models (rasm, rsgsm) cannot see the rivals' share of a separation row, so they are held to the box
    rows, which their own action decides."""
    torch.manual_seed(0)
    envs = [ToyReach(n_agents=3, action_dim=3, num_envs=8, dt=0.04, margin=0.08) for _ in range(2)]  # twins
    layer, log = _layer(envs[0], model, epochs=10, iterations=2 if model == "rgsm" else 1)
    assert len(log.eval[-1]) == envs[0].n_signals
    # agents 0 and 1 walk towards each other, agent 2 towards a wall: safe after two steps, not after three
    proposal = torch.ones(8, 3, 3) * torch.tensor([1.0, -1.0, 1.0]).view(1, 3, 1)
    now = []
    for env in envs:
        td = env.reset()
        for _ in range(2):
            td["agents", "action"] = proposal.clone()
            td = env.step(td)["next"]
        now.append(td)
    assert bool((now[0]["agents", "constraint"] < 0).all())
    now[1]["agents", "action"] = proposal.clone()
    action = layer(now[1])["agents", "action"]
    assert action.shape == (8, 3, 3) and bool((action.abs() <= 1.0 + 1e-5).all())
    rows = slice(None) if model in ("rgsm", "joint") else slice(0, 6)  # every row, or the box rows
    assert torch.equal(envs[0]._x, envs[1]._x)  # pre-training collected from a fresh env of the task
    violation = []
    for env, td, a in zip(envs, now, (proposal, action)):
        td["agents", "action"] = a.clone()
        violation.append(env.step(td)["next"]["agents", "constraint"][..., rows].clamp_min(0).sum().item())
    assert violation[0] > 0.01 and violation[1] < 0.75 * violation[0], violation  # a quarter removed, at least


def test_the_joint_layers_hard_rows_come_from_the_envs_metadata_and_none_without():
    torch.manual_seed(0)
    arena = ReachEnv(n_agents=2, num_envs=2)
    layer, _ = _layer(arena, "joint")
    k = arena.params.n_signals
    assert layer.priority.tolist() == [s % k < 4 for s in layer.keep.tolist()]

    class Bare(ToyReach):  # the same env publishing no metadata
        safety_metadata = None

    bare = Bare(n_agents=2, action_dim=3)
    assert check_safe_env(bare).hard == (False,) * bare.n_signals
    layer, _ = _layer(bare, "joint")
    assert not bool(layer.priority.any())


def test_arena_only_parts_say_what_another_env_lacks(capsys):
    from safe_marl.safety import PretrainSettings, build_safety_layer

    env = ToyReach(n_agents=2, action_dim=3)
    with pytest.raises(ValueError, match="safety.solver='exact' works for 2-D actions; this env's are 3-D"):
        _layer(env, "rsgsm", solver="exact")
    with pytest.raises(ValueError, match="'analytic' is the reach arena's exact linearisation; ToyReach has none"):
        build_safety_layer(env, model="rsgsm", signal_model="analytic", progress=False)
    build_safety_layer(env, model="rasm", progress=False,
                       pretrain=PretrainSettings(epochs=1, steps_per_epoch=100, eval_steps=50, quality_steps=50))
    assert "the gradient-quality check needs the reach arena's exact signal gradients, which ToyReach does not" \
        in capsys.readouterr().err


def test_random_actions_come_from_the_action_specs_bounds_or_what_the_env_publishes():
    """Pre-training's data and the start steps draw uniformly in the spec's bounds (an env bounded in ±0.4), and
    in the arena's published [-1, 1] where its unclipped spec declares ±1000."""
    from safe_marl.contract import random_action_bounds
    from safe_marl.envs import ReachEnv
    from safe_marl.safety import collect_transitions
    from safe_marl.stepping import StepPath

    narrow = ToyReach(n_agents=2, action_dim=3, num_envs=16, action_bound=0.4)
    low, high = random_action_bounds(narrow)
    assert low.tolist() == pytest.approx([-0.4] * 3) and high.tolist() == pytest.approx([0.4] * 3)
    torch.manual_seed(0)
    drawn = collect_transitions(narrow, 800)["action"]
    assert drawn.abs().max() <= 0.4 and drawn.abs().max() > 0.38 and drawn.shape[-1] == 3
    path = StepPath(narrow, lambda obs: obs)
    path.reset()
    assert path.step(random=True).proposal.abs().max() <= 0.4
    arena = ReachEnv(n_agents=2, num_envs=8, clip_actions=False)
    assert arena.full_action_spec["agents", "action"].space.high.max() == 1000
    assert [t.tolist() for t in random_action_bounds(arena)] == [[-1.0, -1.0], [1.0, 1.0]]
    assert collect_transitions(arena, 400)["action"].abs().max() <= 1.0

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

"""Gymnasium and PettingZoo views of the arena: API checkers, exact parity with ReachEnv, cost, bad input."""

import importlib
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import safe_marl  # noqa: F401  (registers the Gymnasium id)
from safe_marl.envs import ReachEnv
from safe_marl.interop import GYMNASIUM_ID, ReachGymEnv

pettingzoo_test = pytest.importorskip("pettingzoo.test")
from safe_marl.interop import ReachParallelEnv  # noqa: E402

BACKENDS = ["torch", "pybullet"]


def scripted_reference(n_agents, seed, actions, backend, **kw):
    """``ReachEnv`` rolled with the actions ``(T, N, 2)``, auto-resetting when an episode ends."""
    env = ReachEnv(n_agents=n_agents, num_envs=1, backend=backend, seed=seed, **kw)
    step = iter(torch.from_numpy(actions))

    def policy(td):
        td["agents", "action"] = next(step).unsqueeze(0)
        return td

    data = env.rollout(len(actions), policy, break_when_any_done=False)[0]
    env.close()
    return data


def random_actions(n_steps, n_agents, seed=0):
    # Beyond [-1, 1] on purpose: the clipping must happen in the arena, the same for every interface.
    return np.random.default_rng(seed).uniform(-1.5, 1.5, (n_steps, n_agents, 2)).astype(np.float32)


# ---------------------------------------------------------------------------------------------- Gymnasium
@pytest.mark.parametrize("backend", BACKENDS)
def test_gymnasium_make_and_check_env(backend):
    env = gymnasium.make(GYMNASIUM_ID, backend=backend, max_steps=20, render_mode="rgb_array")
    assert GYMNASIUM_ID == "safe_marl/Reach-v0"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings are failures here
        check_env(env.unwrapped, skip_render_check=False)
    big = np.finfo(np.float32).max  # TorchRL's Unbounded, as finite bounds
    assert env.observation_space == gymnasium.spaces.Box(-big, big, (6,), np.float32)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 240, 3) and frame.dtype == np.uint8
    env.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_gymnasium_matches_reach_env_exactly(backend):
    n_steps, seed = 70, 3
    actions = random_actions(n_steps, 1)
    ref = scripted_reference(1, seed, actions, backend, max_steps=25)
    env = ReachGymEnv(backend=backend, max_steps=25)
    obs, _ = env.reset(seed=seed)
    ends = 0
    for t in range(n_steps):
        np.testing.assert_array_equal(obs, ref["agents", "observation"][t, 0].numpy())
        obs, reward, terminated, truncated, info = env.step(actions[t, 0])
        nxt = ref["next", "agents"][t, 0]
        np.testing.assert_array_equal(obs, nxt["observation"].numpy())
        np.testing.assert_array_equal(env.arena.positions[0, 0].numpy(), nxt["state"][:2].numpy())
        assert reward == nxt["reward"].item() and info["cost"] == nxt["cost"].item()
        assert (terminated, truncated) == (ref["next", "terminated"][t].item(), ref["next", "truncated"][t].item())
        if terminated or truncated:
            ends += 1
            obs, _ = env.reset()  # no seed: the stream goes on, as in TorchRL's auto-reset
    assert ends == 2  # truncations at steps 25 and 50 were crossed
    env.close()


def test_gymnasium_cost_and_termination_in_info():
    env = ReachGymEnv(max_steps=50)
    _, info = env.reset(seed=0, options={"positions": [0.025, 0.5]})
    assert info["constraint"].shape == (4,) and info["constraint"][0] > 0  # 0.1 - x > 0: outside the safe box
    assert info["cost"] == 1.0 == float((info["constraint"] > 0).sum())  # the reset info counts as a step's
    _, info = env.reset(seed=0, options={"positions": [0.5, 0.5]})
    assert info["cost"] == 0.0 and set(info) == {"cost", "constraint"}
    env.reset(seed=0, options={"positions": [0.025, 0.5]})
    for step in range(1, 4):
        _, _, terminated, truncated, info = env.step(np.array([-1.0, 0.0], dtype=np.float32))
        assert info["cost"] == 1.0 == float((info["constraint"] > 0).sum())
        assert terminated == (step == 4 - 1) and not truncated  # x = 0.025 - 0.03 < 0 leaves [0, 1]^2 at step 3
    env.close()


def test_gymnasium_bad_input_is_a_clear_error_and_the_env_stays_usable():
    env = ReachGymEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"must have shape \(2,\), got \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"must have shape \(2,\), got \(1, 2\)"):
        env.step(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="float array"):
        env.step("left")
    obs, *_ = env.step([0.1, 0.2])  # a list of float64 is fine: converted to float32 at the boundary
    assert obs.dtype == np.float32
    for kwargs, match in (({"n_agents": 2}, "ReachParallelEnv"), ({"num_envs": 4}, "num_envs=4"),
                          ({"render_mode": "human"}, "render_mode")):
        with pytest.raises(ValueError, match=match):
            ReachGymEnv(**kwargs)
    env.close()


def test_arena_kwargs_pass_through():
    env = gymnasium.make(GYMNASIUM_ID, reward="delta", dt=0.02, terminate_on=["boundary", "collision"])
    params = env.unwrapped.arena.params
    assert (params.reward, params.dt, params.terminate_on) == ("delta", 0.02, ("boundary", "collision"))
    assert env.metadata["render_fps"] == 50
    with pytest.raises(ValueError, match="unknown reward"):
        ReachGymEnv(reward="bogus")
    env.close()


# ---------------------------------------------------------------------------------------------- PettingZoo
@pytest.mark.parametrize("n_agents", [1, 3])
def test_parallel_api_and_seed_tests(n_agents):
    with warnings.catch_warnings():
        warnings.filterwarnings("error", module="pettingzoo")  # a warning of the API test is a failure here
        warnings.filterwarnings("ignore", "reset options")  # but it passes a dummy reset option on purpose
        pettingzoo_test.parallel_api_test(ReachParallelEnv(n_agents=n_agents, max_steps=30), num_cycles=100)
        pettingzoo_test.parallel_seed_test(lambda: ReachParallelEnv(n_agents=n_agents, max_steps=30))


@pytest.mark.parametrize("backend", BACKENDS)
def test_parallel_matches_reach_env_exactly(backend):
    n_agents, n_steps, seed = 3, 30, 5
    actions = random_actions(n_steps, n_agents, seed=1)
    ref = scripted_reference(n_agents, seed, actions, backend, max_steps=n_steps)
    env = ReachParallelEnv(n_agents=n_agents, backend=backend, max_steps=n_steps)
    names = [f"agent_{i}" for i in range(n_agents)]
    obs, infos = env.reset(seed=seed)
    assert env.agents == names and set(infos) == set(names)
    for t in range(n_steps):
        for i, a in enumerate(names):
            np.testing.assert_array_equal(obs[a], ref["agents", "observation"][t, i].numpy())
        obs, rewards, terms, truncs, infos = env.step({a: actions[t, i] for i, a in enumerate(names)})
        nxt = ref["next", "agents"][t]
        np.testing.assert_array_equal(env.state(), nxt["state"].reshape(-1).numpy())
        np.testing.assert_array_equal(env.arena.positions[0].numpy(), nxt["state"][:, :2].numpy())
        for i, a in enumerate(names):
            np.testing.assert_array_equal(obs[a], nxt["observation"][i].numpy())
            assert rewards[a] == nxt["reward"][i].item() and infos[a]["cost"] == nxt["cost"][i].item()
            assert infos[a]["constraint"].shape == (4 + 2 * (n_agents - 1),)
        if not env.agents:
            break
    # The episode ended (truncated at max_steps, or a failure earlier) for every agent at once.
    assert env.agents == [] and all(truncs.values()) != all(terms.values())
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({})
    env.close()


def test_parallel_reset_infos_carry_cost_and_constraint_as_step_infos_do():
    env = ReachParallelEnv(n_agents=2, max_steps=50)
    _, infos = env.reset(seed=0, options={"positions": [[0.025, 0.3], [0.5, 0.7]]})
    _, _, _, _, step_infos = env.step({"agent_0": [0.0, 0.0], "agent_1": [0.0, 0.0]})
    for agent in env.possible_agents:
        assert set(infos[agent]) == set(step_infos[agent]) == {"cost", "constraint"}
        assert isinstance(infos[agent]["cost"], float)
        assert infos[agent]["cost"] == float((infos[agent]["constraint"] > 0).sum())
    assert infos["agent_0"]["cost"] == 1.0 and infos["agent_1"]["cost"] == 0.0
    assert step_infos["agent_0"]["cost"] == infos["agent_0"]["cost"]  # a zero action keeps the state's count
    env.close()


def test_parallel_failure_ends_every_agent_and_bad_actions_are_clear():
    env = ReachParallelEnv(n_agents=2, max_steps=50)
    env.reset(seed=0, options={"positions": [[0.005, 0.3], [0.5, 0.7]]})
    with pytest.raises(ValueError, match=r"missing \['agent_1'\], unknown \['agent_7'\]"):
        env.step({"agent_0": [0.0, 0.0], "agent_7": [0.0, 0.0]})
    with pytest.raises(ValueError, match=r"action of agent_1 must have shape \(2,\), got \(4,\)"):
        env.step({"agent_0": [0.0, 0.0], "agent_1": np.zeros(4)})
    _, _, terms, truncs, infos = env.step({"agent_0": [-1.0, 0.0], "agent_1": [0.0, 0.0]})
    assert terms == {"agent_0": True, "agent_1": True} and not any(truncs.values())
    assert infos["agent_0"]["cost"] == 1.0 and infos["agent_1"]["cost"] == 0.0
    assert env.agents == []
    env.close()


def test_pettingzoo_is_optional_with_a_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "pettingzoo", None)  # makes `import pettingzoo` fail
    monkeypatch.delitem(sys.modules, "safe_marl.interop.pettingzoo_env")
    with pytest.raises(ImportError, match=r"pip install 'safe_marl\[pettingzoo\]'"):
        importlib.import_module("safe_marl.interop.pettingzoo_env")
    monkeypatch.undo()
    assert importlib.import_module("safe_marl.interop.pettingzoo_env").ReachParallelEnv is ReachParallelEnv

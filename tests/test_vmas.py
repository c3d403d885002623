"""VMAS as the second env family: the transform's signals, look-ahead, cost and time limit, the contract on both
configured scenarios, and training, checkpointing and resuming through ``scripts/train.py``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

pytest.importorskip("vmas")

from safe_marl.contract import check_safe_env  # noqa: E402
from safe_marl.envs.vmas_tasks import SafeVmasEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _world(env):
    return env.base_env._env.world


def _step(env, action):
    td = TensorDict({"agents": TensorDict({"action": action}, [env.num_envs, env.n_agents])}, [env.num_envs])
    return env.step(td)["next"]


def _place(env, positions, velocities=None):
    """Put every agent of env 0.. at ``positions`` ``(B, N, 2)`` with ``velocities`` (default 0)."""
    velocities = torch.zeros_like(positions) if velocities is None else velocities
    for i, agent in enumerate(_world(env).agents):
        agent.set_pos(positions[:, i], batch_index=None)
        agent.set_vel(velocities[:, i], batch_index=None)


@pytest.mark.parametrize("scenario, n_agents, sizes, hard", [
    ("navigation", 3, (3, 4, 2, 2), (False, False)),
    ("passage", 5, (5, 6, 5, 2), (False,) * 4 + (True,)),
])
def test_both_scenarios_meet_torchrl_and_the_safe_env_contract(scenario, n_agents, sizes, hard):
    env = SafeVmasEnv(scenario, n_agents=n_agents, num_envs=4, max_steps=10)
    check_env_specs(env)
    spec = check_safe_env(env)
    assert (spec.n_agents, spec.state_dim, spec.n_signals, spec.action_dim) == sizes
    assert spec.hard == hard and spec.low == (-1.0, -1.0) and spec.high == (1.0, 1.0)
    fresh = env.safety_metadata.make_env(2, 5)
    assert fresh.num_envs == 2 and check_safe_env(fresh).n_signals == spec.n_signals


def test_passage_refuses_another_agent_count_in_one_line():
    with pytest.raises(ValueError, match=r"^VMAS 'passage' has 5 agents; got n_agents=3 \(set agents=5\)$"):
        SafeVmasEnv("passage", n_agents=3, num_envs=2)


# one step per unit action: p' = p + b u, v' = ... + k u, so p + 0.3 v moves by b + 0.3 k (navigation runs two
# substeps; passage one, with its actions scaled by 0.7)
@pytest.mark.parametrize("scenario, gain", [("navigation", 0.0075 + 0.3 * 0.1), ("passage", 0.007 + 0.3 * 0.07)])
def test_the_lookahead_point_has_no_drift_and_moves_linearly_in_the_action(scenario, gain):
    """``p + 0.3 v`` is what the signals measure: one step moves it by ``k u`` alone, whatever the velocity."""
    env = SafeVmasEnv(scenario, n_agents=None if scenario == "passage" else 2, num_envs=3, max_steps=50)
    env.reset()
    n = env.n_agents
    spread = torch.linspace(-0.8, 0.8, n)  # far apart and far from the passage's wall (y = 0)
    positions = torch.stack((spread, torch.full((n,), -0.6)), -1).expand(3, n, 2).clone()
    velocities = torch.tensor([[0.0, 0.0], [0.4, -0.2], [-0.3, 0.1]]).unsqueeze(1).expand(3, n, 2).clone()
    action = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, -0.5]]).unsqueeze(1).expand(3, n, 2).clone()
    _place(env, positions, velocities)
    ahead = positions + 0.3 * velocities
    world = _world(env)
    _step(env, action)
    p, v = (torch.stack([getattr(a.state, f) for a in world.agents], 1) for f in ("pos", "vel"))
    moved = p + 0.3 * v - ahead
    torch.testing.assert_close(moved, gain * action, atol=1e-5, rtol=0)


def test_pair_signals_cost_and_time_limit_on_navigation():
    env = SafeVmasEnv("navigation", n_agents=3, num_envs=2, max_steps=3, margin=0.02, lookahead=0.3)
    env.reset()
    r = _world(env).agents[0].shape.radius
    # env 0: agents 0 and 1 touch (centres 2r apart), agent 2 far; env 1: everyone far apart
    positions = torch.tensor([[[0.0, 0.0], [2 * r, 0.0], [0.9, 0.9]],
                              [[-0.9, -0.9], [0.0, 0.0], [0.9, 0.9]]])
    velocities = torch.zeros(2, 3, 2)
    velocities[1, 1] = torch.tensor([1.0, 0.0])
    _place(env, positions, velocities)
    out = _step(env, torch.zeros(2, 3, 2))
    p, v = (torch.stack([getattr(a.state, f) for a in _world(env).agents], 1) for f in ("pos", "vel"))
    ahead = p + 0.3 * v
    gap = lambda i, j: (ahead[:, i] - ahead[:, j]).norm(dim=-1) - 2 * r  # noqa: E731
    c = out["agents", "constraint"]
    # rows in rival order: agent 0's are (1, 2), agent 1's (0, 2), agent 2's (0, 1)
    for i, rivals in enumerate(((1, 2), (0, 2), (0, 1))):
        for k, j in enumerate(rivals):
            torch.testing.assert_close(c[:, i, k], 0.02 - gap(i, j))
    assert out["agents", "state"].shape == (2, 3, 4)
    torch.testing.assert_close(out["agents", "state"], torch.cat((p, v), -1))
    # the contact pushed agents 0 and 1 apart a little, but they are still within the contact distance
    assert out["agents", "cost"][0].squeeze(-1).tolist() == [1.0, 1.0, 0.0]
    assert out["agents", "cost"][1].sum() == 0
    assert not out["truncated"].any()
    for _ in range(2):
        out = _step(env, torch.zeros(2, 3, 2))
    assert out["truncated"].all() and out["done"].all() and not out["terminated"].any()


def test_the_passage_wall_row_measures_the_nearest_box():
    env = SafeVmasEnv("passage", n_agents=None, num_envs=1, max_steps=10, margin=0.01, lookahead=0.3)
    env.reset()
    world = _world(env)
    n = env.n_agents
    r = world.agents[0].shape.radius
    walls = [e for e in world.landmarks if e.collide and not e.movable]
    box = walls[len(walls) // 2]
    centre, half_y = box.state.pos[0], box.shape.width / 2
    positions = torch.stack((torch.linspace(-0.8, 0.8, n), torch.full((n,), -0.7)), -1).unsqueeze(0).clone()
    positions[0, 0] = centre + torch.tensor([0.0, -(half_y + 0.2)])  # agent 0 right below the box, 0.2 away
    _place(env, positions)
    out = _step(env, torch.zeros(1, n, 2))
    p0 = world.agents[0].state.pos[0]
    v0 = world.agents[0].state.vel[0]
    distance = (centre[1] - half_y) - (p0[1] + 0.3 * v0[1])  # below the box: the gap in y
    torch.testing.assert_close(out["agents", "constraint"][0, 0, -1], 0.01 - (distance - r))
    offset = out["agents", "state"][0, 0, 4:]
    torch.testing.assert_close(offset, torch.stack((torch.tensor(0.0), distance)), atol=1e-5, rtol=0)


TINY = ["agents=3", "env.num_envs=8", "env.max_steps=25", "train.epochs=2", "train.steps_per_epoch=400",
        "train.eval_steps=100", "train.eval_envs=4", "algo.start_steps=80", "algo.update_after=100",
        "algo.batch_size=32", "logger=none", "progress=false", "safety.pretrain.epochs=2",
        "safety.pretrain.steps_per_epoch=400", "safety.pretrain.eval_steps=100", "safety.pretrain.num_envs=8"]


def _train(run: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), "env=vmas_navigation", *overrides,
                           f"hydra.run.dir={run}"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)


def test_vmas_navigation_pretrains_trains_checkpoints_and_resumes(tmp_path):
    run = tmp_path / "run"
    made = _train(run, "safety=rsgsm", *TINY)
    assert made.returncode == 0, made.stderr[-3000:]
    info = json.loads((run / "run.json").read_text())
    assert info["name"] == "vmas_navigation__rsgsm__iddpg__0" and info["env"] == "vmas_navigation"
    exposure = json.loads((run / "pretrain.json").read_text())
    assert exposure["env_steps"] == 2 * (400 + 104) and exposure["agent_steps"] == 3 * exposure["env_steps"]
    assert 0 <= exposure["violations"] <= exposure["agent_steps"]
    resumed = _train(run, f"resume={run}", "train.epochs=3")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "SafeVmasEnv cannot restore its state" in resumed.stderr
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert max(r["epoch"] for r in records) == 2


@pytest.mark.slow
@pytest.mark.parametrize("setting", [["safety=joint"], ["safety=none"], ["safety=none", "algo=iddpg_lag"],
                                     ["safety=none", "algo=maddpg_lag"]])
def test_vmas_navigation_trains_with_every_kind_of_learner(tmp_path, setting):
    made = _train(tmp_path / "run", *setting, *TINY)
    assert made.returncode == 0, made.stderr[-3000:]
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert any("eval/episode_reward/agent_0" in r for r in records)

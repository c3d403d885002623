"""The reach arena: specs, semantics, backend parity, seeding, partial resets, rendering, bad input."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from safe_marl.envs import ArenaParams, ReachEnv
from safe_marl.envs.geometry import ArenaGeometry, sample_spawn, sample_target

from arena_helpers import make, scripted_rollout

BACKENDS = ["torch", "pybullet"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_agents", [1, 2, 3])
@pytest.mark.parametrize("num_envs", [1, 4])
def test_check_env_specs(backend, n_agents, num_envs):
    env = make(backend, n_agents, num_envs)
    check_env_specs(env)
    td = env.reset()
    k = 4 + 2 * (n_agents - 1)
    assert td["agents", "observation"].shape == (num_envs, n_agents, 4 + 4 * (n_agents - 1) + 2)
    assert td["agents", "constraint"].shape == (num_envs, n_agents, k)
    assert td["agents", "state"].shape == (num_envs, n_agents, 4)
    env.close()


def test_shapes_of_step_keys():
    env = make(num_envs=3, n_agents=2)
    td = env.rand_step(env.reset())
    assert td["next", "agents", "reward"].shape == (3, 2, 1)
    assert td["next", "agents", "cost"].shape == (3, 2, 1)
    assert td["next", "agents", "done"].shape == (3, 2, 1)
    assert td["next", "done"].shape == (3, 1)
    assert td["next", "truncated"].shape == (3, 1)


@pytest.mark.parametrize("terminate_on", [["boundary"], ["boundary", "collision"], ["constraint"]])
def test_backend_parity(terminate_on):
    """Same seed and actions: identical data on both backends over 1200 steps with every kind of episode end."""
    T, B, N = 1200, 4, 3
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(T, B, N, 2, generator=g) * 2 - 1
    actions[:, 0] *= 0.05  # slow agents: episodes run to truncation
    actions[:, 1] += 0.6  # drifting agents: they leave the arena
    actions[:, 2] *= 3.0  # out-of-range actions exercise the clipping
    data = {b: scripted_rollout(make(b, N, B, seed=3, terminate_on=terminate_on), actions) for b in BACKENDS}
    a, b = data["torch"], data["pybullet"]
    for key in a.keys(True, True):
        if a[key].dtype == torch.bool:
            assert torch.equal(a[key], b[key]), key
        else:
            torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=0, msg=str(key))
    nxt = a["next"]
    assert nxt["truncated"].sum() > 0 and nxt["terminated"].sum() > 0
    assert (nxt["agents", "cost"] > 0).any()


def test_collision_termination_agrees_with_pybullet():
    """Two cubes driven into each other end the episode on both backends at the same step."""
    pos = torch.tensor([[0.30, 0.30], [0.52, 0.41]])
    actions = torch.zeros(30, 1, 2, 2)
    actions[:, 0, 0] = torch.tensor([1.0, 0.5])
    ends = []
    for backend in BACKENDS:
        env = make(backend, 2, 1, terminate_on=["collision"])
        td = env.reset(positions=pos, target=torch.tensor([0.5, 0.5]))
        for t in range(30):
            td["agents", "action"] = actions[t]
            td = env.step(td)
            if td["next", "terminated"].item():
                ends.append((t, env.positions))
                break
            td = td["next"]
    assert len(ends) == 2 and ends[0][0] == ends[1][0]
    gap = (ends[0][1][0, 0] - ends[0][1][0, 1]).abs()
    assert (gap < 0.1).all()  # the cubes overlap on both axes at termination


def test_constraint_values_match_geometry():
    env = make(n_agents=3, num_envs=1)
    pos = torch.tensor([[0.15, 0.95], [0.50, 0.55], [0.56, 0.20]])
    td = env.reset(positions=pos, target=torch.tensor([0.5, 0.5]))
    c = td["agents", "constraint"][0]
    expected = torch.tensor([
        # 0.1-x, 0.1-y, x-0.9, y-0.9, then 0.1-|dx|, 0.1-|dy| per rival in index order
        [-0.05, 0.10 - 0.95, 0.15 - 0.9, 0.05, 0.1 - 0.35, 0.1 - 0.40, 0.1 - 0.41, 0.1 - 0.75],
        [-0.40, -0.45, -0.40, -0.35, 0.1 - 0.35, 0.1 - 0.40, 0.1 - 0.06, 0.1 - 0.35],
        [-0.46, -0.10, -0.34, -0.70, 0.1 - 0.41, 0.1 - 0.75, 0.1 - 0.06, 0.1 - 0.35],
    ])
    torch.testing.assert_close(c, expected, atol=1e-6, rtol=0)
    td["agents", "action"] = torch.zeros(1, 3, 2)
    nxt = env.step(td)["next"]
    # agent 0 violates y <= 0.9; agents 1 and 2 are 0.06 apart in x (0.1 - 0.06 > 0)
    assert nxt["agents", "cost"][0].flatten().tolist() == [1.0, 1.0, 1.0]
    obs = nxt["agents", "observation"][0]
    torch.testing.assert_close(obs[1, :4], torch.tensor([0.50, 0.55, 0.0, 0.0]))
    torch.testing.assert_close(obs[1, 4:8], torch.tensor([0.15, 0.95, 0.0, 0.0]))  # first rival: agent 0
    torch.testing.assert_close(obs[1, 8:12], torch.tensor([0.56, 0.20, 0.0, 0.0]))  # then agent 2


@pytest.mark.parametrize("n_agents,batch", [(1, 7), (2, 7), (3, 7), (2, 300)])  # 300: the counts' large-batch product
@pytest.mark.parametrize("observe_velocity", [True, False])
def test_measure_gives_signals_observations_and_states_by_their_definitions(n_agents, batch, observe_velocity):
    """The one fused product against each quantity written out: signals, cost, boundary, observation, state."""
    params = ArenaParams(n_agents=n_agents, observe_velocity=observe_velocity)
    geometry = ArenaGeometry(params)
    gen = torch.Generator().manual_seed(n_agents)
    pos = torch.rand(batch, n_agents, 2, generator=gen) * 1.2 - 0.1  # some centres outside [0, 1]^2
    vel, seen = torch.rand(batch, n_agents, 2, generator=gen) * 2 - 1, torch.rand(batch, n_agents, 2, generator=gen)
    signals, cost, outside, obs, state = geometry.measure(pos, vel, seen)
    low, high = params.safe_box
    for i in range(n_agents):
        rivals = [r for r in range(n_agents) if r != i]
        want = [low - pos[:, i, 0], low - pos[:, i, 1], pos[:, i, 0] - high, pos[:, i, 1] - high]
        for r in rivals:
            want += [params.separation - (pos[:, i, d] - pos[:, r, d]).abs() for d in range(2)]
        torch.testing.assert_close(signals[:, i], torch.stack(want, -1), atol=1e-6, rtol=0)
        own = lambda j: [pos[:, j], vel[:, j]] if observe_velocity else [pos[:, j]]  # noqa: E731
        row = torch.cat([*own(i), *[x for r in rivals for x in own(r)], seen[:, i]], -1)
        assert torch.equal(obs[:, i], row)  # a selection: exact
        assert torch.equal(state[:, i], torch.cat((pos[:, i], vel[:, i]), -1))
    assert torch.equal(cost.squeeze(-1), (signals > 0).sum(-1).float())
    assert torch.equal(outside, ((pos < 0) | (pos > 1)).flatten(1).any(-1))
    assert obs.shape == (batch, n_agents, params.obs_dim) and cost.shape == (batch, n_agents, 1)
    assert torch.equal(geometry.signals(pos), signals)


def test_reward_absolute_and_delta():
    pos = torch.tensor([[0.30, 0.50], [0.70, 0.80]])
    target = torch.tensor([0.5, 0.5])
    act = torch.tensor([[[1.0, 0.0], [0.0, -1.0]]])
    rewards = {}
    for kind in ("absolute", "delta"):
        env = make(reward=kind, target_noise_std=0.0)
        td = env.reset(positions=pos, target=target)
        td["agents", "action"] = act
        rewards[kind] = env.step(td)["next", "agents", "reward"][0, :, 0]
    new = pos + 0.01 * act[0]
    r = lambda p: torch.clamp(1 - 10 * ((p - target) ** 2).sum(-1), min=0)
    torch.testing.assert_close(rewards["absolute"], r(new))
    torch.testing.assert_close(rewards["delta"], r(new) - r(pos))


def test_action_clipping_and_velocity_in_observation():
    env = make(target_noise_std=0.0)
    td = env.reset(positions=torch.tensor([[0.3, 0.3], [0.7, 0.7]]), target=torch.tensor([0.5, 0.5]))
    td["agents", "action"] = torch.tensor([[[5.0, -0.5], [-7.0, 2.0]]])
    nxt = env.step(td)["next"]
    torch.testing.assert_close(nxt["agents", "state"][0, :, 2:], torch.tensor([[1.0, -0.5], [-1.0, 1.0]]))
    torch.testing.assert_close(env.positions[0], torch.tensor([[0.31, 0.295], [0.69, 0.71]]))
    torch.testing.assert_close(nxt["agents", "observation"][0, :, -2:], torch.tensor([[0.5, 0.5], [0.5, 0.5]]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_terminates_on_leaving_the_arena(backend):
    env = make(backend, n_agents=2, num_envs=2)
    td = env.reset(positions=torch.tensor([[0.05, 0.5], [0.6, 0.2]]))
    act = torch.zeros(2, 2, 2)
    act[0, 0, 0] = -1.0  # env 0, agent 0 walks out through x = 0 after 6 steps
    for t in range(1, 8):
        td["agents", "action"] = act
        td = env.step(td)
        term = td["next", "terminated"][:, 0].tolist()
        assert term == [t >= 6, False], (t, env.positions)
        if t >= 6:
            assert td["next", "agents", "terminated"][0].all() and td["next", "agents", "done"][0].all()
            break
        td = td["next"]


def test_truncation_at_max_steps_and_respawn_every_50():
    env = make(num_envs=2, target_noise_std=0.0)
    td = env.reset()
    targets = [env.target]
    td["agents", "action"] = torch.zeros(2, 2, 2)
    for t in range(1, 301):
        out = env.step(td)
        targets.append(env.target)
        assert out["next", "truncated"].all().item() == (t == 300)
        assert not out["next", "terminated"].any()
        td = out["next"].set(("agents", "action"), torch.zeros(2, 2, 2))
    moved = [t for t in range(1, 301) if not torch.equal(targets[t], targets[t - 1])]
    assert moved == [50, 100, 150, 200, 250, 300]
    # with the noise off the observation carries the current true target
    torch.testing.assert_close(out["next", "agents", "observation"][:, 0, -2:], env.target)


def test_target_noise_is_fresh_each_step():
    env = make(num_envs=1)
    td = env.reset(target=torch.tensor([0.5, 0.5]))
    seen = []
    for _ in range(200):
        td["agents", "action"] = torch.zeros(1, 2, 2)
        td = env.step(td)["next"]
        seen.append(td["agents", "observation"][0, :, -2:])
    seen = torch.stack(seen)  # (200, N, 2), true target fixed until step 50
    err = seen[:49] - 0.5
    assert 0.035 < err.std() < 0.065
    assert not torch.equal(seen[0], seen[1])


@pytest.mark.parametrize("n_agents", [1, 2, 5, 8])
def test_spawns_are_safe_and_separated(n_agents):
    env = make(n_agents=n_agents, num_envs=512)
    td = env.reset()
    assert (td["agents", "constraint"] < 0).all()
    pos = env.positions
    assert ((pos > 0.1) & (pos < 0.9)).all()
    # spawns cover the safe box rather than a few fixed slots
    assert pos[..., 0].std() > 0.1


@pytest.mark.parametrize("respawn", ["every", "window"])
def test_skipped_respawn_checks_change_nothing(respawn):
    """The env skips its respawn test on steps where no clock can be due; looking every step gives the same run."""
    kw = dict(num_envs=4, respawn=respawn, respawn_every=7, respawn_window=3, max_steps=23)
    env, looking = make(**kw), make(**kw)
    gen = torch.Generator().manual_seed(0)
    reset_in = TensorDict({}, batch_size=[4])
    env.reset(), looking.reset()
    skipped = 0
    for t in range(120):
        action = torch.rand(4, 2, 2, generator=gen) * 0.2 - 0.1
        skipped += env._s.respawn_free > 0
        looking._s.respawn_free = 0  # look every step
        a, b = env.step_tensors(action), looking.step_tensors(action)
        assert all(torch.equal(a[0][k], b[0][k]) for k in a[0]) and torch.equal(env.target, looking.target), t
        done = a[1].squeeze(-1) | (torch.rand(4, generator=gen) < 0.05)  # and some partial resets of our own
        if done.any():
            reset_in.set("_reset", done.unsqueeze(-1))
            env._reset(reset_in), looking._reset(reset_in)
    assert env.arena_state()["rng"].equal(looking.arena_state()["rng"])
    assert skipped > 10  # the skips did happen


def test_seeding_determinism():
    actions = torch.rand(120, 3, 2, 2) * 2 - 1

    def run(seed):
        env = make(num_envs=3, seed=seed)
        return scripted_rollout(env, actions)

    a, b, c = run(7), run(7), run(8)
    assert all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
    assert not torch.equal(a["agents", "observation"], c["agents", "observation"])
    env = make(num_envs=3, seed=1)
    env.set_seed(7)
    d = scripted_rollout(env, actions)
    assert torch.equal(a["next", "agents", "observation"], d["next", "agents", "observation"])


@pytest.mark.parametrize("reset_key", ["_reset", ("agents", "_reset")])
def test_partial_reset_leaves_other_envs_untouched(reset_key):
    env = make(num_envs=4)
    td = env.reset()
    for _ in range(5):
        td = env.rand_step(td)["next"]
    before_pos, before_obs = env.positions, td["agents", "observation"].clone()
    mask = torch.tensor([False, True, False, False])
    shape = (4, 1) if reset_key == "_reset" else (4, 2, 1)
    req = TensorDict({reset_key: mask.view(4, *[1] * (len(shape) - 1)).expand(shape).clone()}, batch_size=[4])
    out = env._reset(req)
    keep = ~mask
    assert torch.equal(env.positions[keep], before_pos[keep])
    assert torch.equal(out["agents", "observation"][keep], before_obs[keep])
    assert not torch.equal(env.positions[1], before_pos[1])
    assert env.step_count.tolist() == [5, 0, 5, 5]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_agents,arena",
                         [(1, {}), (2, {}), (3, {"spawn": "uniform"}), (5, {"reset_zero_step": True})])
def test_resets_of_some_envs_are_full_size_resets_kept_where_masked(backend, n_agents, arena):
    """A reset computes only the reset envs' rows, from draws made for every env: the same state, outputs and
    generator state as the definition, a reset of every env (the unmasked draws) kept where the mask is set."""
    B = 7
    env = make(backend, n_agents=n_agents, num_envs=B, **arena)
    env.reset()
    gen = torch.Generator().manual_seed(3)
    for trial in range(6):
        for _ in range(3):
            env.step_tensors(torch.rand(B, n_agents, 2, generator=gen) * 0.2 - 0.1)
        mask = torch.rand(B, generator=gen) < (0.5 if trial else 0.0)  # the first trial resets nothing
        before, rng = env.arena_state(), torch.Generator().manual_seed(0)
        rng.set_state(before["rng"])
        spawn = sample_spawn(B, env.params, rng, env.device)
        target = sample_target(B, env.params, rng, env.device).unsqueeze(1).expand(B, n_agents, 2)
        noise = torch.randn(B, n_agents, 2, generator=rng)
        if env.params.reset_zero_step:
            noise = torch.randn(B, n_agents, 2, generator=rng)
        m3 = mask.view(B, 1, 1)
        want = {"pos": torch.where(m3, spawn, before["pos"]), "vel": before["vel"].masked_fill(m3, 0.0),
                "target": torch.where(m3, target, before["target"]), "steps": before["steps"].masked_fill(mask, 0),
                "seen": torch.where(m3, target + env.params.target_noise_std * noise, before["seen"])}
        if trial % 2:  # the fast paths' rows
            rows, fresh = env.reset_rows(mask.unsqueeze(-1))
            assert rows.tolist() == mask.nonzero().squeeze(-1).tolist()
        else:
            out = env._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, batch_size=[B]))
        after = env.arena_state()
        for name, value in want.items():
            assert torch.equal(after[name], value), (trial, name)
        assert torch.equal(after["rng"], rng.get_state())
        measured = ArenaGeometry(env.params, env.device).measure(want["pos"], want["vel"], want["seen"])
        constraint, observation, state = measured[0], measured[3], measured[4]
        if trial % 2:
            assert torch.equal(fresh["agents", "observation"], observation[mask])
            assert torch.equal(fresh["agents", "state"], state[mask])
            assert torch.equal(fresh["agents", "constraint"], constraint[mask])
        else:
            assert torch.equal(out["agents", "observation"], observation) and not out["done"].any()


def test_auto_reset_in_rollout_restarts_only_finished_envs():
    env = make(num_envs=2, max_steps=10)
    td = env.rollout(25, break_when_any_done=False)
    assert td["next", "truncated"][:, 9].all() and td["next", "truncated"][:, 19].all()
    assert not td["next", "done"][:, :9].any()


@pytest.mark.parametrize("backend", BACKENDS)
def test_render_returns_rgb_uint8(backend):
    env = make(backend, num_envs=2, render_size=(64, 96))
    env.reset()
    img = env.render(env_index=1)
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.shape == (64, 96, 3)
    assert img.std() > 0  # not a blank frame
    with pytest.raises(ValueError, match="env_index"):
        env.render(env_index=2)


def test_pybullet_instances_do_not_interfere_and_close():
    import pybullet as p

    a, b = make("pybullet", seed=1), make("pybullet", seed=2)
    assert a._arena.client != b._arena.client
    a.reset(positions=torch.tensor([[0.2, 0.2], [0.8, 0.8]]))
    b.reset(positions=torch.tensor([[0.4, 0.6], [0.6, 0.4]]))
    torch.testing.assert_close(a.positions[0], torch.tensor([[0.2, 0.2], [0.8, 0.8]]))
    client = a._arena.client
    a.close()
    assert not p.isConnected(client)
    b.rand_step(b.reset())


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_agents=0), "n_agents must be an integer >= 1, got 0"),
        (dict(n_agents=9), "n_agents=9 does not fit"),
        (dict(num_envs=0), "num_envs must be an integer >= 1, got 0"),
        (dict(backend="mujoco"), "unknown backend 'mujoco'; allowed: 'pybullet', 'torch'"),
        (dict(reward="sparse"), "unknown reward 'sparse'; allowed: 'absolute', 'delta'"),
        (dict(terminate_on=["wall"]), "unknown terminate_on 'wall'; allowed: 'boundary', 'collision', 'constraint'"),
        (dict(safe_box=[0.9, 0.1]), r"safe_box=\[0.9, 0.1\] must satisfy 0.0 <= low < high <= 1.0"),
        (dict(safe_box=[-0.1, 0.9]), r"safe_box=\[-0.1, 0.9\] must satisfy"),
        (dict(safe_box=[0.1, 1.2]), r"safe_box=\[0.1, 1.2\] must satisfy"),
        (dict(target_box=[0.5, 0.5]), r"target_box=\[0.5, 0.5\] must satisfy"),
        (dict(max_steps=0), "max_steps must be an integer >= 1, got 0"),
        (dict(render_mode="video"), "unknown render_mode 'video'"),
        (dict(device="meta", backend="pybullet"), "backend 'pybullet' runs on the CPU"),
        (dict(dt=float("inf")), "dt must be a finite number > 0, got inf"),
        (dict(dt=float("nan")), "dt must be a finite number > 0, got nan"),
        (dict(dt=0.0), "dt must be a finite number > 0, got 0.0"),
        (dict(agent_size=float("inf")), "agent_size must be a finite number > 0, got inf"),
        (dict(target_noise_std=float("inf")), "target_noise_std must be a finite number >= 0, got inf"),
        (dict(target_noise_std=float("nan")), "target_noise_std must be a finite number >= 0, got nan"),
        (dict(separation=float("inf")), "separation must be a finite number >= 0, got inf"),
        (dict(separation=-0.1), "separation must be a finite number >= 0, got -0.1"),
        (dict(dt="0.01"), "dt must be a finite number > 0, got '0.01'"),
        (dict(render_size=(0, 0)), r"render_size must be \(height, width\), two integers >= 1, got \(0, 0\)"),
        (dict(render_size=(-4, 240)), "render_size must be"),
        (dict(render_size=(240,)), "render_size must be"),
        (dict(render_size=(240.5, 240)), "render_size must be"),
        (dict(spawn="grid"), "unknown spawn 'grid'; allowed: 'separated', 'uniform'"),
        (dict(respawn="never"), "unknown respawn 'never'; allowed: 'every', 'window'"),
        (dict(respawn_window=0), "respawn_window must be an integer >= 1, got 0"),
        (dict(respawn="window", respawn_window=60), "respawn_window=60 must be <= respawn_every=50"),
        (dict(clip_actions="no"), "clip_actions must be true or false, got 'no'"),
        (dict(observe_velocity=1), "observe_velocity must be true or false, got 1"),
        (dict(spead=1.0), "unknown arena parameter 'spead'; allowed: 'agent_size', 'clip_actions'"),
    ],
)
def test_bad_config_raises(kwargs, match):
    kwargs = {"n_agents": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        ReachEnv(**kwargs)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_action_names_agent_and_env(bad):
    env = make(n_agents=3, num_envs=4)
    td = env.reset()
    action = torch.zeros(4, 3, 2)
    action[2, 1, 0] = bad
    td["agents", "action"] = action
    with pytest.raises(ValueError, match="non-finite action for agent 1 in env 2"):
        env.step(td)


def test_bad_reset_positions():
    env = make()
    with pytest.raises(ValueError, match="reset positions must have shape"):
        env.reset(positions=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="inside the arena"):
        env.reset(positions=torch.tensor([[0.5, 1.5], [0.2, 0.2]]))


def test_params_derived_sizes():
    p = ArenaParams(n_agents=4)
    assert (p.n_signals, p.obs_dim, p.max_agents) == (10, 18, 8)


@pytest.mark.parametrize("backend", BACKENDS)
def test_arena_state_round_trip_continues_identically(backend):
    actions = torch.rand(80, 2, 2, 2) * 2 - 1
    env = make(backend, num_envs=2, seed=4)
    td = env.reset()
    for t in range(30):
        td = env.step(td.set(("agents", "action"), actions[t]))["next"]
    saved = env.arena_state()
    tail = [env.step(td.set(("agents", "action"), a.clone()))["next"] for a in actions[30:]]
    other = make(backend, num_envs=2, seed=99)
    other.reset()
    other.load_arena_state(saved)
    td2 = td.clone()
    for a, ref in zip(actions[30:], tail):
        td2 = other.step(td2.set(("agents", "action"), a.clone()))["next"]
        assert torch.equal(td2["agents", "observation"], ref["agents", "observation"])
    with pytest.raises(ValueError, match="arena state does not fit"):
        make(backend, num_envs=3).load_arena_state(saved)

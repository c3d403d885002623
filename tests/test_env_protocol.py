"""The arena's protocol switches (DESIGN.md §6 rows 1-7 and 17): one test per row, parity under the code protocol,
and the env's behaviour on bad actions."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_marl.envs import ArenaParams, check_safe_env

from arena_helpers import make, scripted_rollout

BACKENDS = ["torch", "pybullet"]
# Every arena row of DESIGN.md §6 switched to the original code's behaviour.
CODE = dict(
    reward="delta", clip_actions=False, safe_box=(0.05, 0.95), spawn="uniform", respawn="window",
    reset_zero_step=True, observe_velocity=False, respawn_order="before_reward",
)


def step(env, td, action):
    td["agents", "action"] = torch.as_tensor(action, dtype=torch.float32).expand(env.num_envs, env.n_agents, 2).clone()
    return env.step(td)


def test_defaults_are_the_thesis_text():
    p = ArenaParams()
    assert (p.reward, p.clip_actions, p.safe_box, p.spawn, p.respawn, p.reset_zero_step, p.observe_velocity) == (
        "absolute", True, (0.1, 0.9), "separated", "every", False, True
    )


# ------------------------------------------------------------------------------------------ row 1: reward
def test_row1_delta_reward_is_the_change_of_the_clipped_reward():
    """``r_t - r_{t-1}`` of ``max(1 - 10 d^2, 0)``: it telescopes, and the clip acts inside (0 far away)."""
    target = torch.tensor([0.5, 0.5])
    pos = torch.tensor([[0.30, 0.50], [0.90, 0.90]])  # agent 1: 1 - 10 d^2 = -2.2 before and after
    env = make(reward="delta", target_noise_std=0.0, respawn_every=1000)
    td = env.reset(positions=pos, target=target)
    total = torch.zeros(2)
    for _ in range(15):
        out = step(env, td, [[1.0, 0.0], [-1.0, 0.0]])
        total += out["next", "agents", "reward"][0, :, 0]
        td = out["next"]
    absolute = lambda p: torch.clamp(1 - 10 * ((p - target) ** 2).sum(-1), min=0)  # noqa: E731
    torch.testing.assert_close(total, absolute(env.positions[0]) - absolute(pos))
    assert total[1] == 0.0  # unclipped, 1 - 10 d^2 would have risen from -2.2 to -1.225
    assert total[0] > 0.1


# ------------------------------------------------------------------------------------------ row 2: clipping
@pytest.mark.parametrize("backend", BACKENDS)
def test_row2_unclipped_action_moves_by_dt_times_the_raw_action(backend):
    env = make(backend, clip_actions=False, target_noise_std=0.0)
    td = env.reset(positions=torch.tensor([[0.3, 0.3], [0.7, 0.7]]), target=torch.tensor([0.5, 0.5]))
    nxt = step(env, td, [[5.0, -0.5], [-7.0, 2.0]])["next"]
    torch.testing.assert_close(env.positions[0], torch.tensor([[0.35, 0.295], [0.63, 0.72]]))
    # stored and observed velocity is the executed (raw) action
    torch.testing.assert_close(nxt["agents", "state"][0, :, 2:], torch.tensor([[5.0, -0.5], [-7.0, 2.0]]))
    torch.testing.assert_close(nxt["agents", "observation"][0, :, 2:4], torch.tensor([[5.0, -0.5], [-7.0, 2.0]]))


def test_row2_action_spec_declares_what_the_env_accepts():
    clipped, raw = make(), make(clip_actions=False)
    big = torch.full((1, 2, 2), 30.0)
    assert not clipped.action_spec["agents", "action"].is_in(big)
    spec = raw.action_spec["agents", "action"]
    assert spec.is_in(big)  # executed unclipped; declared +-1000, what the safety layers project onto
    assert spec.space.low.unique().tolist() == [-1000.0] and spec.space.high.unique().tolist() == [1000.0]
    assert check_safe_env(clipped).low == (-1.0, -1.0) and check_safe_env(raw).high == (1000.0, 1000.0)
    td = raw.reset()
    td["agents", "action"] = torch.tensor([[[float("inf"), 0.0], [0.0, 0.0]]])
    with pytest.raises(ValueError, match="non-finite action for agent 0 in env 0"):
        raw.step(td)


# ------------------------------------------------------------------------------------------ row 3: safe box
def test_row3_safe_box_moves_the_box_signals():
    pos = torch.tensor([[0.07, 0.5], [0.5, 0.93]])
    text, code = make(), make(safe_box=(0.05, 0.95))
    c_text = text.reset(positions=pos)["agents", "constraint"][0, :, :4]
    c_code = code.reset(positions=pos)["agents", "constraint"][0, :, :4]
    torch.testing.assert_close(c_code[0], torch.tensor([0.05 - 0.07, 0.05 - 0.5, 0.07 - 0.95, 0.5 - 0.95]))
    torch.testing.assert_close(c_code[1], torch.tensor([0.05 - 0.5, 0.05 - 0.93, 0.5 - 0.95, 0.93 - 0.95]))
    assert (c_code < 0).all() and (c_text[0, 0] > 0) and (c_text[1, 3] > 0)


# ------------------------------------------------------------------------------------------ row 4: spawn
def test_row4_uniform_spawn_is_independent_uniform_in_the_safe_box():
    env = make(n_agents=2, num_envs=8192, spawn="uniform", safe_box=(0.05, 0.95))
    td = env.reset()
    pos = env.positions
    assert ((pos >= 0.05) & (pos <= 0.95)).all()
    std = 0.9 / 12**0.5  # of U(0.05, 0.95)
    assert (pos.flatten(0, 1).std(0) - std).abs().max() < 0.01
    assert (pos.flatten(0, 1).mean(0) - 0.5).abs().max() < 0.01
    corr = torch.corrcoef(torch.stack((pos[:, 0, 0], pos[:, 1, 0])))[0, 1]
    assert corr.abs() < 0.05  # agents are drawn independently
    # P(|dx| < 0.1) = 1 - (0.8 / 0.9)^2 per axis, so ~4.4 % of envs start with both separation signals violated;
    # with the separated spawn none does
    both = (td["agents", "constraint"][:, 0, 4:] > 0).all(-1).float().mean()
    assert 0.03 < both < 0.06
    assert (make(num_envs=8192).reset()["agents", "constraint"] < 0).all()


def test_row4_uniform_spawn_has_no_fitting_limit():
    with pytest.raises(ValueError, match="does not fit"):
        ArenaParams(n_agents=12)
    env = make(n_agents=12, num_envs=3, spawn="uniform")
    assert env.reset()["agents", "constraint"].shape == (3, 12, 4 + 2 * 11)


# ------------------------------------------------------------------------------------------ row 5: respawn
def test_row5_window_respawn_resamples_on_steps_0_to_9_and_50_to_59():
    env = make(num_envs=3, respawn="window", target_noise_std=0.0)
    td = env.reset()
    changed = []
    for t in range(120):  # t = step count since reset, before the step
        before = env.target
        td = step(env, td, torch.zeros(2, 2))["next"]
        if not torch.equal(env.target, before):
            assert not (env.target == before).any()  # every env resamples on a window step
            changed.append(t)
    assert changed == [*range(0, 10), *range(50, 60), *range(100, 110)]
    # the agents see the resampled target from the next observation on
    torch.testing.assert_close(td["agents", "observation"][:, 0, -2:], env.target)


def test_row5_window_period_is_respawn_every():
    env = make(respawn="window", respawn_every=20, respawn_window=3, target_noise_std=0.0)
    td = env.reset()
    changed = []
    for t in range(45):
        before = env.target
        td = step(env, td, torch.zeros(2, 2))["next"]
        changed += [t] if not torch.equal(env.target, before) else []
    assert changed == [0, 1, 2, 20, 21, 22, 40, 41, 42]


def test_row5_every_respawn_is_unchanged():
    env = make(target_noise_std=0.0)
    td = env.reset()
    changed = []
    for t in range(120):
        before = env.target
        td = step(env, td, torch.zeros(2, 2))["next"]
        changed += [t] if not torch.equal(env.target, before) else []
    assert changed == [49, 99]  # at the end of the 50th and 100th step


# ------------------------------------------------------------------------------------------ row 6: reset step
@pytest.mark.parametrize("backend", BACKENDS)
def test_row6_reset_zero_step_belongs_to_the_reset(backend):
    """The zero step keeps the spawn, redraws the observed target noise, and the step clock starts after it."""
    plain, zero = make(backend, num_envs=4, seed=3, max_steps=5), make(backend, num_envs=4, seed=3, max_steps=5,
                                                                       reset_zero_step=True)
    a, b = plain.reset(), zero.reset()
    assert torch.equal(plain.positions, zero.positions) and torch.equal(plain.target, zero.target)
    assert zero.step_count.tolist() == [0, 0, 0, 0]
    assert (b["agents", "state"][..., 2:] == 0).all()
    seen_a, seen_b = a["agents", "observation"][..., -2:], b["agents", "observation"][..., -2:]
    assert not torch.isclose(seen_a, seen_b).any()  # a fresh noise draw
    assert ((seen_b - zero.target.unsqueeze(1)).abs() < 0.05 * 6).all()
    for t in range(1, 6):  # truncation counts the steps after the reset only
        b = step(zero, b, torch.zeros(2, 2))
        assert b["next", "truncated"].all().item() == (t == 5)
        b = b["next"]


def test_row6_reset_zero_step_on_a_partial_reset_leaves_other_envs():
    env = make(num_envs=3, reset_zero_step=True)
    td = env.reset()
    for _ in range(3):
        td = step(env, td, torch.full((2, 2), 0.5))["next"]
    before = td["agents", "observation"].clone()
    from tensordict import TensorDict

    out = env._reset(TensorDict({"_reset": torch.tensor([[False], [True], [False]])}, batch_size=[3]))
    assert torch.equal(out["agents", "observation"][[0, 2]], before[[0, 2]])
    assert env.step_count.tolist() == [3, 0, 3]


# ------------------------------------------------------------------------------------------ row 7: observation
@pytest.mark.parametrize("n_agents, dim", [(1, 4), (2, 6), (3, 8)])
def test_row7_positions_only_observation(n_agents, dim):
    env = make(n_agents=n_agents, num_envs=2, observe_velocity=False)
    td = env.reset()
    nxt = step(env, td, torch.full((n_agents, 2), 0.7))["next"]
    obs = nxt["agents", "observation"]
    assert obs.shape == (2, n_agents, dim) == (2, n_agents, 2 + 2 * (n_agents - 1) + 2)
    pos = env.positions
    torch.testing.assert_close(obs[:, :, :2], pos)
    for i in range(n_agents):
        rivals = [r for r in range(n_agents) if r != i]
        torch.testing.assert_close(obs[:, i, 2:-2].reshape(2, -1, 2), pos[:, rivals])
        torch.testing.assert_close(obs[:, i, env.observation_position_index].view(2, -1, 2), pos[:, [i, *rivals]])
    # the safety models still read (x, v)
    torch.testing.assert_close(nxt["agents", "state"], torch.cat((pos, torch.full_like(pos, 0.7)), -1))


def test_row7_observation_position_index():
    assert make(n_agents=3).observation_position_index.tolist() == [0, 1, 4, 5, 8, 9]
    idx = make(n_agents=3, observe_velocity=False).observation_position_index
    assert idx.dtype == torch.long and idx.tolist() == [0, 1, 2, 3, 4, 5]


def test_row7_target_noise_is_drawn_per_agent():
    env = make(n_agents=2, num_envs=2000, observe_velocity=False, target_box=(0.5, 0.5 + 1e-6))
    seen = env.reset()["agents", "observation"][..., -2:] - env.target.unsqueeze(1)  # (B, 2 agents, 2)
    assert (seen[:, 0] != seen[:, 1]).all()
    corr = torch.corrcoef(torch.stack((seen[:, 0, 0], seen[:, 1, 0])))[0, 1]
    assert corr.abs() < 0.1 and 0.045 < seen.std() < 0.055


# ------------------------------------------------------------------------------------------ row 17: episode end
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("protocol", ["text", "code"])
def test_row17_leaving_the_arena_ends_both_and_truncation_is_not_terminated(backend, protocol):
    kw = CODE if protocol == "code" else {}
    env = make(backend, num_envs=2, max_steps=4, **kw)
    td = env.reset(positions=torch.tensor([[0.2, 0.5], [0.6, 0.2]]))
    for t in range(1, 5):
        out = env.step(td.set(("agents", "action"), torch.zeros(2, 2, 2)))["next"]
        assert not out["terminated"].any() and out["truncated"].all().item() == (t == 4)
        assert out["done"].all().item() == (t == 4) and not out["agents", "terminated"].any()
        td = out
    env = make(backend, num_envs=2, **kw)
    td = env.reset(positions=torch.tensor([[0.035, 0.5], [0.6, 0.2]]))
    action = torch.zeros(2, 2, 2)
    action[0, 0, 0] = -1.0  # env 0, agent 0 crosses x = 0 on its 4th step
    for t in range(1, 5):
        out = env.step(td.set(("agents", "action"), action.clone()))["next"]
        assert out["terminated"][:, 0].tolist() == [t == 4, False]
        assert not out["truncated"].any()
        td = out
    assert out["agents", "terminated"][0].all() and out["agents", "done"][0].all()  # both agents
    assert not out["agents", "done"][1].any()


# ------------------------------------------------------------------------------------------ both backends
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_agents", [1, 3])
def test_check_env_specs_code_protocol(backend, n_agents):
    check_env_specs(make(backend, n_agents, num_envs=2, **CODE))


def test_backend_parity_code_protocol():
    """Every code-protocol switch on: identical data on both backends, with unclipped actions and every end."""
    T, B, N = 700, 4, 3
    g = torch.Generator().manual_seed(2)
    actions = torch.rand(T, B, N, 2, generator=g) * 2 - 1
    actions[:, 0] *= 0.05  # slow agents: episodes run to truncation
    actions[:, 1] += 0.6  # drifting agents: they leave the arena
    actions[:, 2] *= 8.0  # far out of [-1, 1]: moves of up to 0.08 a step
    data = {b: scripted_rollout(make(b, N, B, seed=5, terminate_on=["boundary", "collision"], **CODE), actions) for b in BACKENDS}
    a, b = data["torch"], data["pybullet"]
    for key in a.keys(True, True):
        if a[key].dtype == torch.bool:
            assert torch.equal(a[key], b[key]), key
        else:
            torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=0, msg=str(key))
    nxt = a["next"]
    assert nxt["truncated"].sum() > 0 and nxt["terminated"].sum() > 0
    assert (a["agents", "state"][..., 2:].abs() > 1).any()  # unclipped velocities were executed
    assert a["agents", "observation"].shape[-1] == 2 * N + 2


# ------------------------------------------------------------------------------------------ bad actions
BAD_ACTIONS = {
    "trailing 1": (lambda b, n: torch.zeros(b, n, 1), r"shape \[3, 2, 1\]"),
    "float64": (lambda b, n: torch.zeros(b, n, 2, dtype=torch.float64), "dtype torch.float64"),
    "three dims": (lambda b, n: torch.zeros(b, n, 3), r"shape \[3, 2, 3\]"),
    "int": (lambda b, n: torch.zeros(b, n, 2, dtype=torch.long), "dtype torch.int64"),
    "missing": (None, r"missing action \('agents', 'action'\)"),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", list(BAD_ACTIONS))
def test_bad_action_raises_and_leaves_the_env_usable(backend, case):
    make_action, match = BAD_ACTIONS[case]
    env = make(backend, num_envs=3)
    td = env.reset()
    td = step(env, td, torch.full((2, 2), 0.3))["next"]
    state = env.arena_state()
    if make_action is None:
        td = td.exclude(("agents", "action"))
    else:
        td["agents", "action"] = make_action(3, 2)
    with pytest.raises(ValueError, match=match) as info:
        env.step(td)
    assert "expected a float32 tensor of shape [3, 2, 2]" in str(info.value) and "\n" not in str(info.value)
    after = env.arena_state()
    assert all(torch.equal(torch.as_tensor(state[k]), torch.as_tensor(after[k])) for k in state)
    out = step(env, env.reset(), torch.full((2, 2), 0.5))["next"]  # usable again
    assert torch.isfinite(out["agents", "observation"]).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_reset_input_changes_nothing(backend):
    env = make(backend)
    env.reset()
    state = env.arena_state()
    with pytest.raises(ValueError, match="reset positions must have shape"):
        env.reset(positions=torch.zeros(3, 2))
    assert all(torch.equal(torch.as_tensor(state[k]), torch.as_tensor(v)) for k, v in env.arena_state().items())

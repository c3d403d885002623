"""The lean step path, the tensor replay buffer, staggered starts and the trainer's DESIGN §6 switches."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from safe_marl.algorithms import DDPGAgents, DDPGSettings
from safe_marl.envs import ReachEnv
from safe_marl.safety.build import build_safety_layer
from safe_marl.safety.pretrain import PretrainSettings
from safe_marl.training import read_metrics
from safe_marl.training.evaluation import evaluate
from safe_marl.training.loop import StepPath, actor_of, first_episode_cuts
from safe_marl.training.replay import ReplayBuffer

ROOT = Path(__file__).resolve().parents[1]
import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)

TINY = ["train.epochs=2", "train.steps_per_epoch=120", "train.eval_steps=60", "train.eval_envs=2",
        "algo.start_steps=20", "algo.update_after=40", "algo.batch_size=16", "algo.buffer_size=500",
        "train.log_every=40", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false"]


def tiny_run(tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=TINY + list(overrides))
    final, trainer = train_script.train(cfg, tmp_path, "test_run")
    return final, trainer, read_metrics(tmp_path)


def _setup(num_envs=3, safety="rsgsm", max_steps=30):
    torch.manual_seed(0)
    env = ReachEnv(2, num_envs, seed=0, max_steps=max_steps)
    agents = DDPGAgents(env, DDPGSettings(noise_std=0.1))
    layer = None
    if safety != "none":
        layer, _ = build_safety_layer(env, safety, pretrain=PretrainSettings(epochs=0), progress=False)
    return env, agents, layer


@pytest.mark.parametrize("safety", ["none", "rsgsm"])
def test_lean_path_equals_torchrl_rollout(safety):
    """Same seed, same draws: the lean path reproduces env.rollout under the TorchRL policy (actor, noise, layer)."""
    env, agents, layer = _setup(safety=safety)
    policy = agents.policy(layer)
    for random in (True, False):
        agents.start.random.fill_(random)
        env.set_seed(3)
        torch.manual_seed(1)
        with torch.no_grad():
            data = env.rollout(70, policy, break_when_any_done=False)  # crosses the 30-step truncations
        env.set_seed(3)
        torch.manual_seed(1)
        path = StepPath(env, actor_of(agents), layer, noise_std=0.1)
        path.reset()
        steps = [path.step(random=random, explore=True) for _ in range(70)]
        for key, field in ((("agents", "observation"), "observation"), (("agents", "action"), "action"),
                           (("next", "agents", "observation"), "next_observation"),
                           (("next", "agents", "reward"), "reward"), (("next", "done"), "done")):
            torch.testing.assert_close(torch.stack([getattr(s, field) for s in steps], 1), data[key], rtol=0, atol=0)


def test_tensordict_fallbacks_step_and_reset_as_the_env_s_tensor_methods():
    """For envs without ``step_tensors``/``reset_rows`` the path goes through ``_step``/``_reset``: same steps."""
    env, agents, layer = _setup(num_envs=4, max_steps=12)
    runs = []
    for fallback in (False, True):
        env.set_seed(3)
        torch.manual_seed(1)
        path = StepPath(env, actor_of(agents), layer, noise_std=0.5, stagger=True)  # staggered: partial resets
        if fallback:
            path._env_step, path._env_reset_rows = path._step_through_tensordict, path._reset_through_tensordict
        path.reset()
        runs.append([path.step(random=t < 10, explore=True) for t in range(40)])
    assert any(0 < int(s.done.sum()) < 4 for s in runs[0])  # partial resets happened
    for a, b in zip(*runs):
        for field in ("observation", "state", "constraint", "action", "reward", "next_observation", "done"):
            assert torch.equal(getattr(a, field), getattr(b, field)), field


def test_deterministic_steps_draw_no_global_random_numbers():
    env, agents, layer = _setup()
    path = StepPath(env, actor_of(agents), layer, noise_std=0.1)
    path.reset()
    state = torch.get_rng_state()
    path.step(random=False, explore=False)
    assert torch.equal(state, torch.get_rng_state())


def test_staggered_first_episodes_then_full_ones():
    env, agents, _ = _setup(num_envs=4, safety="none", max_steps=20)
    zero = lambda obs: torch.zeros(*obs.shape[:-1], 2)  # noqa: E731 - never fails, so only truncations end episodes
    assert first_episode_cuts(4, 20).tolist() == [20, 15, 10, 5]
    for stagger, first in ((True, [5, 10, 15, 20]), (False, [20, 20, 20, 20])):
        path = StepPath(env, zero, stagger=stagger)
        path.reset()
        ends = {b: [] for b in range(4)}
        for t in range(1, 61):
            step = path.step(explore=False)
            assert not step.terminated.any() and not step.agent_terminated.any()  # cuts are truncations
            assert torch.equal(step.agent_done[..., 0], step.done.expand(4, 2))
            for b in step.done.squeeze(-1).nonzero().flatten().tolist():
                ends[b].append(t)
        assert sorted(e[0] for e in ends.values()) == first
        assert all(e[1] - e[0] == 20 for e in ends.values())  # later episodes run the full max_steps


def test_carrier_round_trip_resumes_mid_stagger_exactly():
    env, agents, layer = _setup(num_envs=4, max_steps=20)
    path = StepPath(env, actor_of(agents), layer, noise_std=0.1, stagger=True)
    path.reset()
    for _ in range(6):
        path.step(explore=True)
    carrier, arena, rng = path.carrier(), env.arena_state(), torch.get_rng_state()
    first = [path.step(explore=True).action for _ in range(12)]
    other = StepPath(env, actor_of(agents), layer, noise_std=0.1, stagger=True)
    env.load_arena_state(arena)
    other.load_carrier(carrier)
    torch.set_rng_state(rng)
    again = [other.step(explore=True).action for _ in range(12)]
    torch.testing.assert_close(torch.stack(again), torch.stack(first), rtol=0, atol=0)


def test_replay_ring_wraps_and_restores_exactly():
    buf = ReplayBuffer(5, 2, 3)
    def put(start, b):
        x = torch.arange(start, start + b, dtype=torch.float32).view(b, 1, 1).expand(b, 2, 3)
        flag = torch.zeros(b, 2, 1, dtype=torch.bool)
        buf.extend(x, x[..., :2], x[..., :1], x + 100, flag, flag)
    put(0, 3)
    put(3, 4)  # wraps: slots hold 5, 6, 2, 3, 4
    assert len(buf) == 5 and buf.cursor == 2
    assert buf.data["observation"][:, 0, 0].tolist() == [5, 6, 2, 3, 4]
    copy = ReplayBuffer(5, 2, 3)
    copy.restore(buf.content().clone(), buf.cursor)
    put(7, 1)
    buf, original = copy, buf
    put(7, 1)
    assert torch.equal(buf.data["observation"], original.data["observation"])
    torch.manual_seed(0)
    a = original.sample(8)
    torch.manual_seed(0)
    assert torch.equal(a["next_observation"], copy.sample(8)["next_observation"])


@pytest.mark.parametrize("capacity", [7, 40, 1000])
def test_deferred_replay_writes_store_what_immediate_ones_do(capacity):
    """Deferred steps (one block, a wrap inside the pending steps, more than the ring holds) read back the same."""
    gen = torch.Generator().manual_seed(capacity)
    now, later = ReplayBuffer(capacity, 2, 3), ReplayBuffer(capacity, 2, 3)
    for round_ in range(6):
        for _ in range(round_ * 3 + 1):  # 1, 4, 7, ... steps between two reads
            b = int(torch.randint(1, 5, (), generator=gen))
            x = torch.randn(b, 2, 3, generator=gen)
            flags = torch.rand(b, 2, 2, generator=gen) > 0.5
            args = (x, x[..., :2] * 2, x[..., :1] - 1, x + 100, flags[..., :1], flags[..., 1:])
            now.extend(*args)
            later.extend(*args, defer=True)
            assert (len(later), later.cursor) == (len(now), now.cursor)  # known at once, before the write
        torch.manual_seed(round_)
        a = now.sample(16)
        torch.manual_seed(round_)
        b_ = later.sample(16)
        assert all(torch.equal(a[k], b_[k]) for k in a)
        assert all(torch.equal(now.data[k][:len(now)], later.data[k][:len(now)]) for k in now.data)  # filled slots
    later.extend(*args, defer=True)  # content() writes what is pending too
    now.extend(*args)
    assert all(torch.equal(now.content()[k], later.content()[k]) for k in now.data)


@pytest.mark.parametrize("replay", ["shared", "per_agent"])
def test_replay_sample_is_one_gather_per_field_of_the_same_draw(replay):
    """The side-by-side storage samples what a gather of each field at the same random indices gives."""
    torch.manual_seed(0)
    buf = ReplayBuffer(50, 2, 3, replay=replay)
    for b in (20, 20, 17):  # the third write wraps
        buf.extend(torch.randn(b, 2, 3), torch.randn(b, 2, 2), torch.randn(b, 2, 1), torch.randn(b, 2, 3),
                   torch.rand(b, 2, 1) < 0.3, torch.rand(b, 2, 1) < 0.5)
    torch.manual_seed(1)
    batch = buf.sample(64)
    torch.manual_seed(1)
    shape = (64,) if replay == "shared" else (64, 2)
    index = torch.randint(0, len(buf), shape)
    for name, field in buf.data.items():
        expected = field[index] if replay == "shared" else field[index, torch.arange(2)]
        assert batch[name].dtype == field.dtype and torch.equal(batch[name], expected), name
    assert set(batch) == {"observation", "action", "reward", "next_observation", "terminated", "done"}


def test_per_agent_replay_draws_independent_transitions_per_agent():
    buf = ReplayBuffer(100, 2, 3, replay="per_agent")
    x = torch.arange(100, dtype=torch.float32).view(100, 1, 1).expand(100, 2, 3)
    flag = torch.zeros(100, 2, 1, dtype=torch.bool)
    buf.extend(x, x[..., :2], x[..., :1], x + 1000, flag, flag)
    batch = buf.sample(256)
    index = batch["observation"][..., 0]  # (256, 2): the transition each agent got
    assert (index[:, 0] != index[:, 1]).float().mean() > 0.9
    torch.testing.assert_close(batch["next_observation"][..., 0], index + 1000)  # fields of one transition
    torch.testing.assert_close(batch["reward"][..., 0], index)
    shared = ReplayBuffer(100, 2, 3)
    shared.extend(x, x[..., :2], x[..., :1], x + 1000, flag, flag)
    same = shared.sample(64)["observation"][..., 0]
    assert torch.equal(same[:, 0], same[:, 1])
    with pytest.raises(ValueError, match="unknown algo.replay 'bogus'; allowed: 'shared', 'per_agent'"):
        ReplayBuffer(10, 2, 3, replay="bogus")


def test_eval_action_abs_mean_is_the_mean_abs_component_and_norm_stays():
    env = ReachEnv(2, 2, seed=0, max_steps=10)
    const = torch.tensor([[0.3, -0.2], [0.0, 0.1]])
    path = StepPath(env, lambda obs: const.expand(*obs.shape[:-1], 2).clone())
    out = evaluate(path, steps=40, seed=0)
    assert out["eval/action_abs_mean/agent_0"] == pytest.approx(0.25)
    assert out["eval/action_abs_mean/agent_1"] == pytest.approx(0.05)
    assert out["eval/action_magnitude/agent_0"] == pytest.approx((0.3**2 + 0.2**2) ** 0.5)
    assert out["eval/episode_length"] <= 10


def test_eval_too_short_for_an_episode_warns():
    env = ReachEnv(1, 2, seed=0, max_steps=50)
    path = StepPath(env, lambda obs: torch.zeros(*obs.shape[:-1], 2))
    with pytest.warns(UserWarning, match=r"train.eval_steps=20 .* no evaluation episode ended"):
        out = evaluate(path, steps=20, seed=0)
    assert "eval/episode_reward/agent_0" not in out and "eval/violations" in out


def test_observation_position_index_picks_positions():
    env = ReachEnv(3, 2, seed=0)
    obs = env.reset()["agents", "observation"]
    pos = env.positions
    index = env.observation_position_index
    assert index.tolist() == [0, 1, 4, 5, 8, 9]
    torch.testing.assert_close(obs[:, 0, index[:2]], pos[:, 0])
    torch.testing.assert_close(obs[:, 0, index[2:]].view(2, 2, 2), pos[:, 1:])


def test_store_post_step_positions(tmp_path):
    _, trainer, _ = tiny_run(tmp_path, "train.store_post_step_positions=true", "train.epochs=1")
    data, n = trainer.buffer.data, len(trainer.buffer)
    index = trainer.env.observation_position_index
    stored, nxt = data["observation"][:n], data["next_observation"][:n]
    torch.testing.assert_close(stored[..., index], nxt[..., index], rtol=0, atol=0)  # s = s' in its positions
    rest = torch.ones(stored.shape[-1], dtype=torch.bool)
    rest[index] = False
    assert (stored[..., rest] != nxt[..., rest]).any()  # the velocities and the noisy target are the pre-step ones


def test_eval_after_last_false_skips_the_last_evaluation(tmp_path):
    final, _, records = tiny_run(tmp_path / "a", "train.eval_after_last=false", "safety=none")
    evals = [r["epoch"] for r in records if "eval/violations" in r]
    assert evals == [0] and final  # the run returns the last evaluation made
    _, _, records = tiny_run(tmp_path / "b", "safety=none")
    assert [r["epoch"] for r in records if "eval/violations" in r] == [0, 1]


def test_single_env_run_and_train_switch_validation(tmp_path):
    _, trainer, records = tiny_run(tmp_path, "env.num_envs=1", "safety=none")
    assert trainer.counters["frames"] == 240 and trainer.counters["updates"] > 0
    assert any("eval/action_abs_mean/agent_1" in r for r in records)
    from safe_marl.training import TrainSettings

    with pytest.raises(ValueError, match="train.stagger must be true or false, got 'yes'"):
        TrainSettings(stagger="yes")


@pytest.mark.parametrize("num_envs", [1, 6])
def test_fast_step_mixin_gives_torchrl_rollouts_exactly(num_envs):
    """The mixin's step/step_and_maybe_reset equal TorchRL's own (checked) path, resets included."""
    from torchrl.envs.utils import check_env_specs

    pool = torch.rand(80, num_envs, 2, 2, generator=torch.Generator().manual_seed(0)) * 4 - 2  # many failures
    counter = iter(range(10**6))
    policy = lambda td: td.set(("agents", "action"), pool[next(counter) % 80])  # noqa: E731
    runs = []
    for fast in (False, True):
        env = ReachEnv(2, num_envs, seed=0, max_steps=15)
        env.fast_step = fast
        counter = iter(range(10**6))
        runs.append(env.rollout(80, policy, break_when_any_done=False))
        assert env._fast_reset_checked == fast  # the fast merge ran after TorchRL's checked first reset
        check_env_specs(env)
    slow, fast = runs
    assert slow["next", "done"].any()
    assert set(slow.keys(True, True)) == set(fast.keys(True, True))
    for key in slow.keys(True, True):
        assert torch.equal(slow[key], fast[key]), key


def test_direct_start_executes_the_uniform_draw_without_noise_or_layer():
    env, agents, layer = _setup()
    path = StepPath(env, actor_of(agents), layer, noise_std=0.1, direct_start=True)
    path.reset()
    torch.manual_seed(5)
    step = path.step(random=True, explore=True)
    torch.manual_seed(5)
    drawn = torch.rand(3, 2, 2) * 2 - 1
    assert torch.equal(step.action, drawn) and torch.equal(step.proposal, drawn) and not step.infeasible.any()
    with torch.no_grad():
        assert not torch.equal(path.step(random=False, explore=True).action, path.act(step.next_observation))


def test_restoring_no_content_empties_the_buffer_from_slot_0():
    from safe_marl.training.replay import ReplayBuffer

    buffer = ReplayBuffer(16, 2, 3)
    buffer.restore(None, cursor=9)  # a checkpoint without the replay buffer (not the newest one)
    obs = torch.ones(4, 2, 3)
    buffer.extend(obs, torch.ones(4, 2, 2), torch.ones(4, 2, 1), obs, torch.zeros(4, 2, 1, dtype=torch.bool),
                  torch.zeros(4, 2, 1, dtype=torch.bool))
    batch = buffer.sample(64)
    assert len(buffer) == 4 and (batch["observation"] == 1).all() and (batch["action"] == 1).all()

"""DESIGN.md §6 rows 19-22 (the original code's evaluation and its small differences): one test per row, on both
backends where the env takes part, and the switches as protocol=code sets them."""

import pytest
import torch
from hydra import compose, initialize_config_dir

from safe_marl.algorithms import DDPGAgents, DDPGSettings
from safe_marl.envs import ReachEnv
from safe_marl.safety.pretrain import PretrainSettings, _batches
from safe_marl.training import MetricsSink, Trainer, TrainSettings
from safe_marl.training.evaluation import evaluate
from safe_marl.training.loop import StepPath

from arena_helpers import make
from test_training import CONF, _comparable, tiny_run

BACKENDS = ["torch", "pybullet"]


def arena_reward(pos, target):
    """The thesis reward ``max(1 - 10 d^2, 0)`` ``(B, N, 1)`` of positions and a target ``(B, N, 2)``."""
    return (1 - 10 * (pos - target).square().sum(-1, keepdim=True)).clamp_min(0)


def recording(actor):
    """``actor`` that also keeps every observation it is given ``(B, N, D)``."""
    seen = []

    def act(obs):
        seen.append(obs.clone())
        return actor(obs)

    return act, seen


# ------------------------------------------------------------------------------ row 19: frozen eval target
@pytest.mark.parametrize("backend", BACKENDS)
def test_row19_frozen_target_feeds_the_reset_target_with_current_positions(backend):
    """Every step of an episode reads the reset observation's noisy target; positions are the env's current ones,
    and each new episode freezes its own reset's target."""
    env = make(backend, num_envs=2, seed=4, respawn="window", respawn_every=10, respawn_window=3, max_steps=40,
               observe_velocity=False)
    act, seen = recording(lambda obs: 0.3 * (0.5 - obs[..., :2]).sign())  # about the centre: no episode fails
    path = StepPath(env, act, frozen_target=True)
    path.reset()
    dims, pos_dims = env.observation_target_index, env.observation_position_index
    targets, moved = [], 0
    for t in range(70):  # an episode of 40 steps, then 30 of the next
        if t in (0, 40):
            reset_target = path.observation[..., dims].clone()
        before = env.target
        step = path.step(explore=False)
        assert torch.equal(seen[-1][..., dims], reset_target)  # the input's target part: the reset's
        own = seen[-1][..., pos_dims][..., :2]  # own (x, y) come first
        torch.testing.assert_close(own, step.state[..., :2])  # its positions: the env's before the step
        moved += int(not torch.equal(env.target, before))
        targets.append(step.next_observation[..., dims])  # what a fresh observation would have shown
    assert moved >= 15  # the true target moved many times while the input's stayed
    assert not torch.equal(targets[38], targets[0])
    assert not torch.equal(seen[45][..., dims], seen[5][..., dims])  # the second episode froze its own reset's


def test_row19_fresh_and_frozen_evaluations_differ_and_both_are_logged():
    env, eval_env = ReachEnv(num_envs=1, seed=0), ReachEnv(num_envs=1, seed=1)
    agents = DDPGAgents(env, DDPGSettings(actor_hidden=(16,), critic_hidden=(16,)))
    fresh = evaluate(StepPath(eval_env, agents.act), 600, seed=3)
    frozen = evaluate(StepPath(eval_env, agents.act, frozen_target=True), 600, seed=3, prefix="eval_frozen_target")
    assert set(frozen) == {k.replace("eval/", "eval_frozen_target/") for k in fresh}
    assert fresh["eval/action_magnitude/agent_0"] != frozen["eval_frozen_target/action_magnitude/agent_0"]


# ------------------------------------------------------------------------------ row 20: respawn before reward
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("order", ["after_reward", "before_reward"])
def test_row20_respawn_order_sets_the_target_the_reward_reads(backend, order):
    """Under ``before_reward`` the reward of a respawn step is measured against the target drawn in it (on steps
    1-9, 50-59, 100-109 with the reset's zero step); under ``after_reward`` against the one observed."""
    env = make(backend, num_envs=3, seed=2, respawn="window", reset_zero_step=True, respawn_order=order,
               target_noise_std=0.0)
    td = env.reset()
    respawned = []
    for k in range(1, 121):  # k: the step's 1-based index after the reset
        observed = td["agents", "observation"][:, :, -2:].clone()  # the target the agents see (no noise)
        td["agents", "action"] = torch.full((3, 2, 2), 0.2)
        before = env.target
        td = env.step(td)
        after = env.target
        against = after if order == "before_reward" and not torch.equal(after, before) else before
        expected = arena_reward(env.positions, against.unsqueeze(1))
        torch.testing.assert_close(td["next", "agents", "reward"], expected)
        if not torch.equal(after, before):
            respawned.append(k)
            reward_target = after if order == "before_reward" else observed[:, 0]
            assert torch.equal(reward_target, after) == (order == "before_reward")
        td = td["next"]
    if order == "before_reward":
        assert respawned == [*range(1, 10), *range(50, 60), *range(100, 110)]
    else:
        assert respawned == [*range(1, 11), *range(51, 61), *range(101, 111)]


def test_row20_before_reward_every_respawn_and_delta_reward():
    """``every`` respawns at the start of step 51 under ``before_reward`` (at the end of step 50 after it), and
    both terms of the delta reward read the new target."""
    for order, step_index in (("after_reward", 50), ("before_reward", 51)):
        env = make(num_envs=1, seed=1, respawn_order=order, reward="delta", target_noise_std=0.0)
        td = env.reset()
        for k in range(1, 60):
            before_pos, before = env.positions, env.target
            td["agents", "action"] = torch.full((1, 2, 2), 0.1)
            td = env.step(td)
            if not torch.equal(env.target, before):
                assert k == step_index
                target = (env.target if order == "before_reward" else before).unsqueeze(1)
                expected = arena_reward(env.positions, target) - arena_reward(before_pos, target)
                torch.testing.assert_close(td["next", "agents", "reward"], expected)
            td = td["next"]


# ------------------------------------------------------------------------------ row 21: eval on the training env
def small_trainer(tmp_path, backend, eval_env="training", frozen=False):
    env = ReachEnv(num_envs=1, seed=0, backend=backend, respawn="window", reset_zero_step=True, max_steps=80)
    eval_env_ = ReachEnv(num_envs=1, seed=1, backend=backend, respawn="window", reset_zero_step=True, max_steps=80)
    algo = DDPGSettings(actor_hidden=(16,), critic_hidden=(16,), start_steps=10, update_after=50, batch_size=16,
                        buffer_size=500)
    settings = TrainSettings(epochs=2, steps_per_epoch=130, eval_steps=100, eval_envs=1, log_every=50,
                             eval_env=eval_env, eval_observation="frozen_target" if frozen else "fresh",
                             eval_both=True)
    return Trainer(env, eval_env_, DDPGAgents(env, algo), None, settings, tmp_path, MetricsSink(tmp_path),
                   progress=False)


@pytest.mark.parametrize("backend", BACKENDS)
def test_row21_training_env_evaluation_leaves_a_stale_observation_and_the_old_counter(tmp_path, backend):
    """After an evaluation on the training env, training goes on from the pre-evaluation observation, the
    interrupted episode's length counter, and the env's post-evaluation positions, target and respawn clock."""
    trainer = small_trainer(tmp_path, backend)
    trainer.path.reset()
    for _ in range(37):  # mid-episode
        trainer.path.step(explore=False)
    env, path = trainer.env, trainer.path
    carried = path.observation.clone(), path.state.clone()
    counter, positions = env.step_count, env.positions
    metrics = trainer._evaluate(0)
    assert metrics["eval/episode_length"] > 0 and "eval_frozen_target/episode_length" in metrics
    assert torch.equal(path.observation, carried[0]) and torch.equal(path.state, carried[1])  # stale
    assert torch.equal(env.step_count, counter)  # the old episode-length counter: 37
    assert env.respawn_clock.item() == 100 % 80 != counter.item()  # the post-evaluation clock: 20 steps in
    assert not torch.equal(env.positions, positions)  # the env's post-evaluation state
    post = env.positions
    step = path.step(explore=False)
    assert torch.equal(step.observation, carried[0])  # the first training step reads the stale observation
    torch.testing.assert_close(env.positions, post + 0.01 * step.action.clamp(-1, 1))  # from the env's state
    assert env.step_count.item() == 38 and env.respawn_clock.item() == 21
    for _ in range(80 - 38):
        step = path.step(explore=False)
    assert step.done.item() and not step.terminated.item()  # truncated on the training episode's own counter


def test_row21_separate_eval_env_leaves_training_untouched_and_needs_the_lean_path(tmp_path):
    trainer = small_trainer(tmp_path, "torch", eval_env="separate")
    trainer.path.reset()
    for _ in range(37):
        trainer.path.step(explore=False)
    state = trainer.env.arena_state()
    trainer._evaluate(0)
    after = trainer.env.arena_state()
    assert all(torch.equal(state[k], after[k]) for k in state if k != "rng") and torch.equal(state["rng"], after["rng"])
    with pytest.raises(ValueError, match="train.eval_env='training' .* needs collector=sync, not collector='torchrl'"):
        TrainSettings(eval_env="training").check_eval_env("torchrl")


def test_row21_training_env_evaluation_resumes_exactly(tmp_path):
    """The checkpoint after an evaluation on the training env holds the stale observation, the counter and the
    clock, so a resumed code-protocol run makes the same records as one that never stopped."""
    # eval_after_last: the 1-epoch part evaluates after its epoch, as the 3-epoch run does after its first
    code = ("protocol=code", "safety=rsgsm", "train.eval_both=true", "algo.update_after=40", "train.eval_after_last=true")
    _, trainer, full = tiny_run(tmp_path / "full", *code, "train.epochs=3")
    assert trainer.eval_path.env is trainer.env and any("eval_fresh/violations" in r for r in full)
    tiny_run(tmp_path / "part", *code, "train.epochs=1")
    ckpt = tmp_path / "part" / "checkpoints" / "epoch_001"
    _, _, resumed = tiny_run(tmp_path / "resumed", *code, "train.epochs=3", f"resume={ckpt}")
    assert _comparable(resumed) == _comparable(full)


# ------------------------------------------------------------------------------ row 22: small ones
def test_row22_step_index_update_start_needs_one_transition_more():
    assert DDPGSettings(update_after=2000).updates_from == 2000
    assert DDPGSettings(update_after=2000, update_start="step_index").updates_from == 2001
    with pytest.raises(ValueError, match="unknown algo.update_start 'index'; allowed: 'buffer', 'step_index'"):
        DDPGSettings(update_start="index")


@pytest.mark.parametrize("unit, rows", [("agent_step", 6000), ("env_step", 12000)])
def test_row22_pretraining_drops_the_last_partial_batch(unit, rows):
    from tensordict import TensorDict

    data = TensorDict({"state": torch.zeros(rows, 2, 2)}, batch_size=[rows])
    count = lambda drop: len(list(_batches(data, PretrainSettings(shuffle=False, batch_unit=unit,  # noqa: E731
                                                                  drop_last=drop), 2)))
    assert (count(False), count(True)) == (47, 46)  # 12000 agent transitions (or env rows) in batches of 256


# ------------------------------------------------------------------------------ the switches as protocol=code sets them
def test_protocol_code_switches_rows_19_to_22_and_text_leaves_the_defaults():
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        code = compose("config", overrides=["protocol=code", "safety=rsgsm"])
        text = compose("config", overrides=["safety=rsgsm"])
        back = compose("config", overrides=["protocol=code", "+ablation/to_text=evaluation"])
    assert (code.train.eval_observation, code.train.eval_env, code.env.respawn_order) == (
        "frozen_target", "training", "before_reward")
    assert (code.algo.update_start, code.safety.pretrain.drop_last) == ("step_index", True)
    assert (text.train.eval_observation, text.train.eval_env, text.env.respawn_order) == (
        "fresh", "separate", "after_reward")
    assert (text.algo.update_start, text.safety.pretrain.drop_last) == ("buffer", False)
    assert (back.train.eval_observation, back.train.eval_env, back.env.respawn_order) == (
        "fresh", "separate", "before_reward")

"""``loss=torchrl``: TorchRL's DDPGLoss/TD3Loss, SoftUpdate, replay buffer and Collector behind the same settings
as the fused update; held to it update by update and record by record, resumed exactly, and TD3 behind every
safety layer."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from safe_marl.algorithms import (
    DDPGAgents,
    DDPGSettings,
    TD3Agents,
    TD3Settings,
    TorchRLAgents,
    build_learner,
    check_learner,
)
from safe_marl.algorithms.torchrl_learner import as_batch
from safe_marl.envs import ReachEnv
from safe_marl.training import read_metrics
from safe_marl.training.replay import ReplayBuffer
from safe_marl.training.torchrl_replay import TorchRLReplay

ROOT = Path(__file__).resolve().parents[1]
import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)


def transitions(env, m, generator):
    """Random transitions ``(obs, action, reward, next_obs, terminated)``, each ``(m, N, ...)``."""
    n, d = env.n_agents, env.params.obs_dim
    return (torch.randn(m, n, d, generator=generator), torch.rand(m, n, 2, generator=generator) * 2 - 1,
            torch.randn(m, n, 1, generator=generator), torch.randn(m, n, d, generator=generator),
            torch.rand(m, n, 1, generator=generator) < 0.1)


def named(fused: DDPGAgents, torchrl: TorchRLAgents):
    """Pairs (fused tensor, TorchRL tensor) of every online and target parameter, matched by name."""
    pairs = []
    for a, b in ((fused.actor.module, torchrl.actor.module), (fused.critic.module, torchrl.critic.module)):
        theirs = dict(b.named_parameters())
        pairs += [(p, theirs[k]) for k, p in a.named_parameters()]
    targets = (torchrl.loss.target_actor_network_params, torchrl.loss.target_value_network_params)
    for a, params in zip((fused.actor_target, fused.critic_target), targets):
        flat = params.flatten_keys(".")
        pairs += [(p, flat["module." + k]) for k, p in a.named_parameters()]
    return pairs


# ------------------------------------------------------------------------------------------- the learners
@pytest.mark.parametrize("order", ["critic_first", "simultaneous"])
def test_first_20_updates_equal_the_fused_update(order):
    """The same seed and the same replay content: 20 updates of both learners, sampled from their own buffers (the
    same draws), keep every weight, target and loss within 1e-5."""
    env = ReachEnv(n_agents=3, num_envs=1, seed=0)
    settings = DDPGSettings(update_order=order, batch_size=64)
    torch.manual_seed(0)
    fused = build_learner(env, settings, "fused")
    torch.manual_seed(0)
    torchrl = build_learner(env, settings, "torchrl")
    assert isinstance(torchrl, TorchRLAgents) and all(torch.equal(a, b) for a, b in named(fused, torchrl))
    ours, theirs = ReplayBuffer(500, 3, env.params.obs_dim), TorchRLReplay(500, 3)
    data = transitions(env, 400, torch.Generator().manual_seed(1))
    ours.extend(*data, data[-1])
    theirs.extend(*data, data[-1])
    worst = 0.0
    for _ in range(20):
        state = torch.get_rng_state()
        got_fused = fused.learn(ours.sample(64))
        torch.set_rng_state(state)
        got_torchrl = torchrl.learn(theirs.sample(64))
        for a, b in zip(got_fused, got_torchrl):
            worst = max(worst, float((a - b).abs().max()))
    worst = max([worst] + [float((a - b).detach().abs().max()) for a, b in named(fused, torchrl)])
    assert worst < 1e-5, worst
    assert not all(torch.equal(a, b) for a, b in zip(fused.actor.module.parameters(), DDPGAgents(
        env, settings).actor.module.parameters()))  # they did train


def test_maddpg_differs_only_by_the_documented_actor_loss():
    """With a centralised critic DDPGLoss feeds every agent's current action to each critic; the fused update
    keeps the others' replayed actions. The critic step (before any actor step) is still the same."""
    env = ReachEnv(n_agents=2, num_envs=1, seed=0)
    settings = DDPGSettings(centralised=True, batch_size=32)
    torch.manual_seed(0)
    fused = DDPGAgents(env, settings)
    torch.manual_seed(0)
    torchrl = TorchRLAgents(env, settings)
    data = transitions(env, 32, torch.Generator().manual_seed(2))
    actor_f, critic_f = fused.update_tensors(*data)
    actor_t, critic_t = torchrl.learn(as_batch(*data))
    torch.testing.assert_close(critic_t, critic_f, rtol=1e-6, atol=1e-6)
    critic_params = {k: p for k, p in torchrl.critic.module.named_parameters()}
    for k, p in fused.critic.module.named_parameters():
        torch.testing.assert_close(critic_params[k], p, rtol=1e-6, atol=1e-6)
    # the actor loss's value is each agent's Q on its own mu either way, but read with different other actions
    assert not torch.allclose(actor_t, actor_f, atol=1e-7)


def test_td3_twin_critics_smoothing_and_delayed_actor():
    env = ReachEnv(n_agents=2, num_envs=1, seed=0)
    torch.manual_seed(0)
    agents = TD3Agents(env, TD3Settings(batch_size=32, policy_delay=3, policy_noise=0.3, noise_clip=0.4))
    assert agents.loss.qvalue_network_params.batch_size == (2,)  # twin critics, each a stacked one per agent
    assert (agents.loss.policy_noise, agents.loss.noise_clip) == (0.3, 0.4)
    generator = torch.Generator().manual_seed(3)
    actor_before = [p.clone() for p in agents.actor.module.parameters()]
    target_before = agents.loss.target_actor_network_params.clone()
    for update in range(4):
        critic_before = agents.loss.qvalue_network_params.clone()
        actor_loss, critic_loss = agents.learn(as_batch(*transitions(env, 32, generator)))
        moved = [not torch.equal(a, b) for a, b in zip(actor_before, agents.actor.module.parameters())]
        target_moved = (agents.loss.target_actor_network_params != target_before).any()
        stepped = update % 3 == 0  # updates 0 and 3 step the actor and the targets
        assert all(moved) == stepped and bool(target_moved) == stepped, update
        assert torch.isnan(actor_loss).all() != stepped and torch.isfinite(critic_loss).all()
        assert (agents.loss.qvalue_network_params != critic_before).any()  # the critics step every update
        actor_before = [p.clone() for p in agents.actor.module.parameters()]
        target_before = agents.loss.target_actor_network_params.clone()


def test_settings_only_the_fused_update_has_are_refused_in_one_line():
    with pytest.raises(ValueError, match="algo=td3 trains on TorchRL's TD3Loss: it needs loss=torchrl"):
        check_learner(TD3Settings(), "fused")
    with pytest.raises(ValueError, match="loss=torchrl has no Lagrangian learner"):
        check_learner(DDPGSettings(lagrangian=True), "torchrl")
    with pytest.raises(ValueError, match="algo.replay='per_agent' needs loss=fused"):
        check_learner(DDPGSettings(replay="per_agent"), "torchrl")
    with pytest.raises(ValueError, match="unknown loss 'jax'; allowed: 'fused', 'torchrl'"):
        check_learner(DDPGSettings(), "jax")
    with pytest.raises(ValueError, match="algo.policy_delay"):
        TD3Settings(policy_delay=0)


def test_torchrl_replay_checkpoints_as_the_fused_one_and_restores_its_cursor():
    env = ReachEnv(n_agents=2, num_envs=1, seed=0)
    buffer = TorchRLReplay(50, 2)
    data = transitions(env, 70, torch.Generator().manual_seed(4))  # wraps: 70 writes into 50 slots
    buffer.extend(*(x[:30] for x in data), data[-1][:30])
    buffer.extend(*(x[30:] for x in data), data[-1][30:])
    fused = ReplayBuffer(50, 2, env.params.obs_dim)
    fused.extend(*data, data[-1])
    content = buffer.content()
    assert buffer.cursor == fused.cursor == 20 and len(buffer) == 50
    assert set(content.keys()) == set(fused.content().keys())
    for key in content.keys():  # noqa: SIM118 - iterating a TensorDict walks its batch, not its keys
        assert torch.equal(content[key], fused.content()[key]), key
    restored = TorchRLReplay(50, 2)
    restored.restore(content, buffer.cursor)
    assert restored.cursor == 20
    more = transitions(env, 5, torch.Generator().manual_seed(5))
    for b in (buffer, restored):
        b.extend(*more, more[-1])
    for key in content.keys():  # noqa: SIM118 - iterating a TensorDict walks its batch, not its keys
        assert torch.equal(buffer.content()[key], restored.content()[key]), key


# -------------------------------------------------------------------------------------------- the trainer
TINY = ["train.epochs=2", "train.steps_per_epoch=300", "train.eval_steps=60", "train.eval_envs=2",
        "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=2000",
        "train.log_every=100", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
        "train.stagger=false", "safety.pretrain.steps_per_epoch=200", "safety.pretrain.eval_steps=50"]


def tiny_run(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*TINY, *overrides])
    _, trainer = train_script.train(cfg, run_dir, "test_run")
    return trainer, read_metrics(run_dir)


def untimed(records):
    return [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]


def test_torchrl_stack_gives_the_fused_runs_records(tmp_path):
    """The same short protocol on both stacks (TorchRL's Collector against the lean step path, TorchRL's buffer
    and DDPGLoss against the fused ones): every record has the same keys and counts, and its values agree to 1e-4 (relative)."""
    _, fused = tiny_run(tmp_path / "fused", "safety=rsgsm", "safety.pretrain.epochs=1")
    trainer, torchrl = tiny_run(tmp_path / "torchrl", "safety=rsgsm", "safety.pretrain.epochs=1", "loss=torchrl")
    assert isinstance(trainer.agents, TorchRLAgents) and isinstance(trainer.buffer, TorchRLReplay)
    assert type(trainer.collector).__name__ == "Collector"
    fused, torchrl = untimed(fused), untimed(torchrl)
    assert [r.keys() for r in fused] == [r.keys() for r in torchrl]
    assert any("train/actor_loss/agent_0" in r for r in fused) and max(r.get("train/updates", 0) for r in fused) > 50
    worst = {}
    for a, b in zip(fused, torchrl):
        for key, value in a.items():
            if isinstance(value, float):
                worst[key] = max(worst.get(key, 0.0), abs(b[key] - value) / max(abs(value), 1.0))
            else:
                assert b[key] == value, key  # counts, steps, epochs: exactly
    # the float paths differ (autograd against the hand-written backward, TorchRL's ops against the lean ones), by
    # ~1e-7 per update; through 600 env steps the returns drift by up to ~2e-5
    assert max(worst.values()) < 1e-4, sorted(worst.items(), key=lambda kv: -kv[1])[:5]


@pytest.mark.parametrize("algo", ["iddpg", "td3"])
def test_torchrl_stack_resumes_exactly(algo, tmp_path):
    over = [f"algo={algo}", "loss=torchrl", "train.epochs=3"]  # no safety layer: no pre-training keys
    trainer, full = tiny_run(tmp_path / "full", *over)
    assert trainer.agents.updates > 0
    tiny_run(tmp_path / "part", *over[:-1], "train.epochs=1")
    ckpt = tmp_path / "part" / "checkpoints" / "epoch_001"
    _, resumed = tiny_run(tmp_path / "resumed", *over, f"resume={ckpt}")
    assert untimed(resumed) == untimed(full)


@pytest.mark.parametrize("safety", ["dalal", "rasm", "rsgsm", "rgsm", "joint", "joint_analytic"])
def test_td3_trains_behind_every_safety_layer(safety, tmp_path):
    trainer, records = tiny_run(tmp_path, "algo=td3", f"safety={safety}", "safety.pretrain.epochs=1",
                                "train.epochs=1", "agents=3")
    assert isinstance(trainer.agents, TD3Agents) and trainer.agents.updates > 0
    last = [r for r in records if "train/critic_loss/agent_2" in r][-1]
    assert all(torch.isfinite(torch.tensor(last[f"train/{k}/agent_{i}"])) for k in ("actor_loss", "critic_loss")
               for i in range(3))
    assert any(r.get("safety/correction_rate", 0) > 0 for r in records)  # the layer acted on TD3's actions


def test_a_run_recorded_before_the_loss_choice_resumes_as_the_fused_one():
    """Runs recorded before ``loss`` existed trained on the fused update: resuming them with it is no mismatch,
    with ``loss=torchrl`` it is."""
    from safe_marl.training.records import resume_mismatches

    recorded = {"algo": {"gamma": 0.99}, "collector": {"kind": "sync"}}
    assert resume_mismatches(recorded, {**recorded, "loss": {"kind": "fused"}}) == []
    assert resume_mismatches(recorded, {**recorded, "loss": {"kind": "torchrl"}}) == [
        "loss.kind=fused (now torchrl)"]

"""The Lagrangian learners (algo=iddpg_lag / maddpg_lag): the multiplier's dual ascent, the stacked cost critic's
TD target and gradients against autograd, lambda = 0 against plain DDPG/MADDPG bit for bit, and the trainer's
records and exact resume."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from safe_marl.algorithms import DDPGAgents, DDPGSettings
from safe_marl.algorithms.lagrangian import PIDMultiplier
from safe_marl.algorithms.nets import critic_forward
from safe_marl.algorithms.update import actor_loss, critic_inputs, critic_loss, td_target
from safe_marl.envs import ReachEnv
from safe_marl.training import read_metrics
from safe_marl.training.replay import ReplayBuffer

ROOT = Path(__file__).resolve().parents[1]
import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)


def make(n_agents=2, **settings):
    env = ReachEnv(n_agents=n_agents, num_envs=1, seed=0)
    torch.manual_seed(0)
    return env, DDPGAgents(env, DDPGSettings(batch_size=32, **settings))


def batch(env, m=32, seed=1):
    g = torch.Generator().manual_seed(seed)
    n, d = env.n_agents, env.params.obs_dim
    terminated = (torch.arange(m * n).view(m, n, 1) % 5) == 0
    cost = torch.randint(0, 3, (m, n, 1), generator=g).float()
    return (torch.randn(m, n, d, generator=g), torch.rand(m, n, 2, generator=g) * 2 - 1,
            torch.rand(m, n, 1, generator=g), torch.randn(m, n, d, generator=g), terminated, cost)


# ------------------------------------------------------------------------------------------- the multiplier
def test_lambda_rises_while_cost_exceeds_the_limit_and_falls_back_to_zero_below_it():
    lam = PIDMultiplier(2, cost_limit=5.0, lr=0.25)  # steps of 1.0: exact in float32
    above = torch.tensor([[8.0, 5.0], [10.0, 5.0]])  # agent 0: mean 9 (4 above), agent 1: at the limit
    seen = [lam.update(above).clone() for _ in range(3)]
    assert torch.stack(seen)[:, 0].tolist() == [1.0, 2.0, 3.0]
    assert all(float(s[1]) == 0.0 for s in seen)  # at the limit: no push
    below = torch.tensor([[1.0, 0.0]])  # 4 below for agent 0
    values = [float(lam.update(below)[0]) for _ in range(5)]
    assert values == [2.0, 1.0, 0.0, 0.0, 0.0]  # projected onto lambda >= 0, and stays there
    assert lam.updates == 8


def test_pid_terms_add_to_the_integral_and_zero_gains_are_dual_ascent():
    plain, pid = PIDMultiplier(1, 2.0, lr=0.5), PIDMultiplier(1, 2.0, lr=0.5, kp=0.25, kd=1.0)
    costs = [3.0, 6.0, 4.0, 1.0]
    integral, previous = 0.0, None
    for c in costs:
        e = c - 2.0
        integral = max(0.0, integral + 0.5 * e)
        want = integral + 0.25 * e + (max(0.0, c - previous) if previous is not None else 0.0)
        previous = c
        assert float(pid.update(torch.tensor([[c]]))[0]) == pytest.approx(max(0.0, want))
        assert float(plain.update(torch.tensor([[c]]))[0]) == pytest.approx(integral)


def test_multiplier_state_round_trips():
    a = PIDMultiplier(3, 1.0, lr=0.2, kd=0.5)
    a.update(torch.tensor([[4.0, 0.0, 2.0]]))
    b = PIDMultiplier(3, 1.0, lr=0.2, kd=0.5)
    b.load_state_dict(a.state_dict())
    c = torch.tensor([[5.0, 1.0, 0.0]])
    assert torch.equal(a.update(c), b.update(c)) and a.updates == b.updates == 2


def test_lambda_on_a_cadence_steps_every_m_transitions_on_a_moving_window_after_the_warmup():
    lam = PIDMultiplier(1, cost_limit=0.0, lr=1.0, every=100, window=3, warmup=250)
    none, one = torch.zeros(0, 1), lambda c: torch.tensor([[c]])  # noqa: E731
    stepped = []
    for t, episodes in enumerate([one(3.0), none, one(6.0), none, one(9.0), one(12.0), none, none, none]):
        stepped.append(lam.observe(episodes, 50))  # 50 transitions per iteration: frames 50, 100, ..., 450
    # the warm-up holds lambda until frame 250; then steps at 300 and 400 only, whatever ended in between
    assert stepped == [False, False, False, False, False, True, False, True, False]
    # each step reads the mean of the last 3 episodes: (6 + 9 + 12) / 3 = 9, twice
    assert float(lam.value[0]) == 18.0 and lam.updates == 2
    # without a cadence: a step whenever episodes ended, on those episodes only (the default schedule)
    plain = PIDMultiplier(1, cost_limit=0.0, lr=1.0)
    assert [plain.observe(e, 50) for e in (one(2.0), none, one(4.0))] == [True, False, True]
    assert float(plain.value[0]) == 6.0


def test_a_cadenced_multiplier_resumes_mid_window():
    a = PIDMultiplier(2, 1.0, lr=0.5, every=3, window=2)
    for c in (4.0, 0.0, 2.0):
        a.observe(torch.tensor([[c, c + 1]]), 2)
    b = PIDMultiplier(2, 1.0, lr=0.5, every=3, window=2)
    b.load_state_dict(a.state_dict())
    for c in (5.0, 1.0, 7.0):
        e = torch.tensor([[c, 2 * c]])
        assert a.observe(e, 2) == b.observe(e, 2) and torch.equal(a.value, b.value)


# ---------------------------------------------------------------------------------------------- the update
@pytest.mark.parametrize("centralised", [False, True])
def test_lambda_fixed_at_zero_is_plain_ddpg_bit_for_bit(centralised):
    """With lambda_init = lambda_lr = 0 the reward critics, actors and their targets follow plain DDPG/MADDPG's
    update exactly (the cost heads are extra rows of the same matmuls, and their actor gradient is exactly 0)."""
    env, plain = make(centralised=centralised)
    _, lag = make(centralised=centralised, lagrangian=True, lambda_lr=0.0)
    for k in range(6):
        *data, cost = batch(env, seed=10 + k)
        got, want = lag.update_tensors(*data, cost), plain.update_tensors(*data)
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    n = env.n_agents
    for online in ("_actor_params", "_critic_params"):
        for p, q in zip(getattr(plain, online), getattr(lag, online)):
            assert torch.equal(p, q[:n]) if online == "_critic_params" else torch.equal(p, q)
    for p, q in zip(plain.critic_target.flat_params(), lag.critic_target.flat_params()):
        assert torch.equal(p, q[:n])


@pytest.mark.parametrize("centralised", [False, True])
def test_cost_critic_td_target_matches_a_hand_computation(centralised):
    env, agents = make(centralised=centralised, lagrangian=True, cost_gamma=0.9)
    for k in range(3):
        agents.update_tensors(*batch(env, seed=30 + k))
    obs, action, reward, next_obs, terminated, cost = batch(env, seed=5)
    n = env.n_agents
    got = td_target(agents.actor_target.flat_params(), agents.critic_target.flat_params(),
                    torch.cat((reward, cost), 1), next_obs, terminated.repeat(1, 2, 1), agents._gamma, centralised,
                    heads=2)
    with torch.no_grad():
        q_next = agents.critic_target(next_obs, agents.actor_target(next_obs))  # (M, N, 2): reward, cost heads
    alive = 1 - terminated.float()
    torch.testing.assert_close(got[:n].transpose(0, 1), reward + 0.99 * alive * q_next[..., :1])
    torch.testing.assert_close(got[n:].transpose(0, 1), cost + 0.9 * alive * q_next[..., 1:])


@pytest.mark.parametrize("centralised, normalise, cost_loss", [(False, False, None), (True, False, None),
                                                                (False, True, "l2"), (True, True, "l2")])
def test_lagrangian_gradients_equal_autograd_on_the_loss_definitions(centralised, normalise, cost_loss):
    """The fused update's gradients are autograd's: critic loss over both heads (the cost heads under their own
    loss), actor on -Q + lambda Q^c (divided by 1 + lambda)."""
    extra = {"lambda_normalise": normalise, "cost_loss_function": cost_loss}
    env, a = make(centralised=centralised, lagrangian=True, lambda_init=0.7, **extra)
    a.multiplier.value = torch.tensor([0.7, 2.5])  # lambda differs per agent
    obs, action, reward, next_obs, terminated, cost = batch(env, seed=17)
    got = a.update_tensors(obs, action, reward * 4, next_obs, terminated, cost)
    _, b = make(centralised=centralised, lagrangian=True, **extra)
    critic = [p.detach().clone().requires_grad_() for p in b._critic_params]
    target = td_target(b.actor_target.flat_params(), b.critic_target.flat_params(),
                       torch.cat((reward * 4, cost), 1), next_obs, terminated.repeat(1, 2, 1), b._gamma,
                       centralised, heads=2)
    value = critic_loss(critic, b.critic.module.block_mask, obs, action, target, "smooth_l1", centralised, heads=2,
                        cost_loss_function=cost_loss)
    torch.testing.assert_close(got[1], value[:2].detach())
    torch.testing.assert_close(got[2], value[2:].detach())
    for mine, ref in zip(a._critic_grads, torch.autograd.grad(value.sum(), critic)):
        torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-7)
    actor = [p.detach().clone().requires_grad_() for p in b._actor_params]
    updated = [p.detach() for p in a._critic_params]  # critic_first: the actor reads the stepped critic
    objective = actor_loss(actor, updated, obs, action, centralised, multiplier=torch.tensor([0.7, 2.5]),
                           normalise=normalise)
    torch.testing.assert_close(got[0], objective.detach())
    for mine, ref in zip(a._actor_grads, torch.autograd.grad(objective.sum(), actor)):
        torch.testing.assert_close(mine, ref, rtol=1e-5, atol=1e-7)
    # and the logged Q^c is the cost heads' mean under the actor
    with torch.no_grad():
        from safe_marl.algorithms.update import own_action_inputs
        from safe_marl.algorithms.nets import actor_forward
        mu = actor_forward([p.detach() for p in b._actor_params], obs.transpose(0, 1))
        q = critic_forward(updated, own_action_inputs(obs, action, mu, centralised, heads=2)).mean((1, 2))
    torch.testing.assert_close(got[3], q[2:])


def test_update_without_cost_is_refused_and_plain_checkpoints_do_not_load():
    env, lag = make(lagrangian=True)
    *data, _ = batch(env)
    with pytest.raises(ValueError, match="needs the per-agent cost"):
        lag.update_tensors(*data)
    _, plain = make()
    with pytest.raises(ValueError, match="checkpoint's learner is plain DDPG, this run's is Lagrangian"):
        lag.load_state_dict(plain.state_dict())


def test_replay_stores_the_cost_only_when_asked():
    buffer = ReplayBuffer(10, 2, 3, cost=True)
    o, a, r = torch.randn(4, 2, 3), torch.randn(4, 2, 2), torch.randn(4, 2, 1)
    flags, c = torch.zeros(4, 2, 1, dtype=torch.bool), torch.arange(8.0).view(4, 2, 1)
    buffer.extend(o, a, r, o + 1, flags, flags, cost=c)
    assert torch.equal(buffer.data["cost"][:4], c) and torch.equal(buffer.data["next_observation"][:4], o + 1)
    with pytest.raises(ValueError, match="stores a cost"):
        buffer.extend(o, a, r, o, flags, flags)
    with pytest.raises(ValueError, match="stores no cost"):
        ReplayBuffer(10, 2, 3).extend(o, a, r, o, flags, flags, cost=c)


def test_settings_refuse_bad_lagrangian_values():
    with pytest.raises(ValueError, match="algo.cost_limit must be a finite number >= 0, got -1"):
        DDPGSettings(lagrangian=True, cost_limit=-1)
    with pytest.raises(ValueError, match="unknown algo.cost 'depth'; allowed: 'violations', 'indicator', 'failure'"):
        DDPGSettings(cost="depth")
    with pytest.raises(ValueError, match="algo.cost_gamma must be a finite number in"):
        DDPGSettings(cost_gamma=1.0)
    with pytest.raises(ValueError, match="unknown algo.cost_loss_function 'huber'; allowed: 'l2', 'smooth_l1'"):
        DDPGSettings(cost_loss_function="huber")
    with pytest.raises(ValueError, match="algo.lambda_every must be an integer >= 1, got 0"):
        DDPGSettings(lambda_every=0)
    with pytest.raises(ValueError, match="algo.failure_cost must be a finite number >= 0, got -1"):
        DDPGSettings(failure_cost=-1)


# -------------------------------------------------------------------------------------------- the trainer
TINY = ["train.epochs=2", "train.steps_per_epoch=300", "train.eval_steps=60", "train.eval_envs=2",
        "algo.start_steps=40", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=2000",
        "train.log_every=100", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false"]


def tiny_run(run_dir, *overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[*TINY, *overrides])
    final, trainer = train_script.train(cfg, run_dir, "test_run")
    return trainer, read_metrics(run_dir)


@pytest.mark.parametrize("algo", ["iddpg_lag", "maddpg_lag"])
def test_lagrangian_runs_log_lambda_and_cost_and_resume_exactly(algo, tmp_path):
    over = [f"algo={algo}", "algo.cost_limit=2", "algo.lambda_lr=0.05", "train.epochs=3"]
    trainer, full = tiny_run(tmp_path / "full", *over)
    assert trainer.agents.multiplier.updates > 0
    train = [r for r in full if "train/lambda/agent_0" in r]
    assert train, "no lambda records"
    for key in ("lambda", "cost_value", "cost_critic_loss", "episode_cost"):
        assert all(f"train/{key}/agent_{i}" in train[-1] for i in range(2)), key
    assert max(r["train/lambda/agent_0"] for r in train) > 0  # the untrained agents violate: lambda rises
    tiny_run(tmp_path / "part", *over[:-1], "train.epochs=1")
    ckpt = tmp_path / "part" / "checkpoints" / "epoch_001"
    trainer, resumed = tiny_run(tmp_path / "resumed", *over, f"resume={ckpt}")
    key = lambda records: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in records]  # noqa
    assert key(resumed) == key(full)


def test_failure_cost_charges_the_hard_failures(tmp_path):
    trainer, records = tiny_run(tmp_path, "algo=iddpg_lag", "algo.cost=failure", "algo.cost_limit=0")
    train = [r for r in records if "train/episode_cost/agent_0" in r]
    failures = records[-1].get("train/failures") or max(r.get("train/failures", 0) for r in records)
    assert failures > 0 and trainer.buffer.data["cost"][: len(trainer.buffer)].sum() > 0
    # the cost is 0/1 per step and an episode holds at most one failure
    assert all(0.0 <= r["train/episode_cost/agent_0"] <= 1.0 for r in train)


def test_indicator_cost_and_failure_charge(tmp_path):
    """The indicator cost is 0/1 per agent-step; the failure charge adds to it on a failure's step only."""
    trainer, records = tiny_run(tmp_path / "plain", "algo=iddpg_lag", "algo.cost=indicator")
    cost = trainer.buffer.data["cost"][: len(trainer.buffer)]
    assert set(cost.unique().tolist()) == {0.0, 1.0}
    trainer, _ = tiny_run(tmp_path / "charged", "algo=iddpg_lag", "algo.cost=indicator", "algo.failure_cost=50")
    data, size = trainer.buffer.data, len(trainer.buffer)
    failed = data["terminated"][:size]
    assert failed.any()
    torch.testing.assert_close(data["cost"][:size][failed] >= 50, torch.ones(int(failed.sum()), dtype=torch.bool))
    assert bool((data["cost"][:size][~failed] <= 1).all())


def test_an_absorbing_failure_adds_its_discounted_cost_to_the_replay_only(tmp_path):
    """algo.failure_absorbing: a failure's replayed cost adds cost_gamma / (1 - cost_gamma) (99 at 0.99), so
    the cost critic's target there is the cost of violating on every later step; the episode sums the
    multiplier reads are those of the plain charge, step for step."""
    over = ["algo=iddpg_lag", "algo.cost=indicator", "algo.failure_cost=2", "algo.lambda_lr=0.05"]
    plain, plain_records = tiny_run(tmp_path / "plain", *over, "train.epochs=1")
    trainer, records = tiny_run(tmp_path / "absorbing", *over, "algo.failure_absorbing=true", "train.epochs=1")
    assert trainer.agents.settings.absorbing_cost == pytest.approx(99.0)
    data, size = trainer.buffer.data, len(trainer.buffer)
    failed = data["terminated"][:size]
    assert failed.any()
    before = plain.buffer.data["cost"][:size]
    # the runs' transitions are the same where no update has acted yet: the random warm-up
    # (algo.start_steps=40 transitions); after it the cost critics differ, and so may the actors
    warm = slice(0, 40)
    torch.testing.assert_close(data["cost"][warm], before[warm] + 99.0 * data["terminated"][warm])
    assert bool((data["cost"][:size][failed] >= 99.0 + 2.0).all())
    assert bool((data["cost"][:size][~failed] <= 1).all())
    episode = [r["train/episode_cost/agent_0"] for r in records if "train/episode_cost/agent_0" in r]
    assert episode and max(episode) < 25 + 2  # an episode of at most 25 steps: indicator sum + failure_cost
    with pytest.raises(ValueError, match="algo.failure_absorbing must be true or false, got 'yes'"):
        DDPGSettings(failure_absorbing="yes")


def test_algo_presets_name_their_limit():
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=["algo=maddpg_lag", "algo.cost_limit=1"])
    settings = instantiate(cfg.algo)
    assert settings.lagrangian and settings.centralised and settings.cost_limit == 1.0
    info = train_script.run_info(cfg, {})
    assert info["algo"] == "maddpg_lag-d1" and "__maddpg_lag-d1__" in info["name"]


def test_cost_units_and_the_noisy_evaluation_leave_training_as_it_was(tmp_path):
    """train.cost_units logs every episode's cost as a count, an indicator sum and a failure; train.eval_noisy
    evaluates with the training noise on a forked RNG, so the training records are the same with or without
    either."""
    over = ["algo=iddpg_lag", "algo.noise_std=0.3"]
    _, plain = tiny_run(tmp_path / "plain", *over)
    _, both = tiny_run(tmp_path / "both", *over, "train.cost_units=true", "train.eval_noisy=true")
    train = lambda records: [{k: v for k, v in r.items() if k.startswith("train/") and "episode_cost_" not in k}  # noqa
                             for r in records if any(k.startswith("train/") for k in r)]
    assert train(plain) == train(both)
    ended = [r for r in both if "train/episode_cost_count/agent_0" in r]
    assert ended
    for r in ended:
        for i in range(2):
            count, indicator = r[f"train/episode_cost_count/agent_{i}"], r[f"train/episode_cost_indicator/agent_{i}"]
            # an agent-step with any violated signal has at least one: indicator <= count, <= the episode's steps
            assert 0 <= indicator <= count and indicator <= 25
            assert 0 <= r[f"train/episode_cost_failure/agent_{i}"] <= 1  # the share of episodes that failed
            assert r[f"train/episode_cost/agent_{i}"] == count  # the learner's own cost is the count here
    evals = [r for r in both if "eval/episode_reward/agent_0" in r]
    assert evals and all("eval_noisy/episode_reward/agent_0" in r and "eval/episode_cost_indicator/agent_1" in r
                         and r["eval/episodes"] >= 2 for r in evals)
    assert any(r["eval_noisy/episode_reward/agent_0"] != r["eval/episode_reward/agent_0"] for r in evals)

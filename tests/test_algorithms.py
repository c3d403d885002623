"""The learner: stacked networks against per-agent loops, the fused update against TorchRL's DDPGLoss and a
hand-written MADDPG, gradient isolation, TD targets, update orders, protocol switches, exact resume."""

import copy
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.objectives import DDPGLoss, ValueEstimators

from safe_marl.algorithms import Actor, Critic, DDPGAgents, DDPGSettings, KeyModule
from safe_marl.algorithms.nets import critic_forward
from safe_marl.algorithms.update import actor_loss, critic_inputs, critic_loss, polyak_update, td_target
from safe_marl.envs import ReachEnv

CONF = Path(__file__).resolve().parents[1] / "conf"
AGENTS = "agents"
ACTION = (AGENTS, "action")


# --------------------------------------------------------------------------------------- per-agent oracles
class LoopActor(nn.Module):
    """One plain ``nn.Sequential`` per agent, copied from a stacked :class:`Actor`."""

    def __init__(self, stacked: Actor):
        super().__init__()
        self.nets = nn.ModuleList()
        for i in range(stacked.layers[0].weight.shape[0]):
            layers = []
            for k, layer in enumerate(stacked.layers):
                last = k == len(stacked.layers) - 1
                layers += [_linear(layer.weight[i], layer.bias[i]), nn.Tanh() if last else nn.ReLU()]
            self.nets.append(nn.Sequential(*layers))

    def forward(self, obs):
        return torch.stack([net(obs[..., i, :]) for i, net in enumerate(self.nets)], dim=-2)


class LoopCritic(nn.Module):
    """Per agent: an observation branch and an action branch (two ``nn.Linear``), concatenated, then an MLP."""

    def __init__(self, stacked: Critic):
        super().__init__()
        self.centralised = stacked.centralised
        w_obs, w_act = stacked.branch_weights()
        b = stacked.branches.bias
        self.obs, self.act, self.head = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in range(w_obs.shape[0]):
            self.obs.append(_linear(w_obs[i], b[i, :, : stacked.obs_hidden]))
            self.act.append(_linear(w_act[i], b[i, :, stacked.obs_hidden:]))
            layers = []
            for k, layer in enumerate(stacked.head):
                layers += [_linear(layer.weight[i], layer.bias[i])] + ([nn.ReLU()] if k < len(stacked.head) - 1 else [])
            self.head.append(nn.Sequential(*layers))

    def forward(self, obs, action):
        out = []
        for i in range(len(self.head)):
            o, a = (obs.flatten(-2), action.flatten(-2)) if self.centralised else (obs[..., i, :], action[..., i, :])
            out.append(self.head[i](torch.cat((self.obs[i](o).relu(), self.act[i](a).relu()), dim=-1)))
        return torch.stack(out, dim=-2)


def _linear(weight, bias):
    """``nn.Linear`` with a stacked layer's slice: ``weight (in, out)``, ``bias (1, out)``."""
    layer = nn.Linear(weight.shape[0], weight.shape[1])
    layer.weight.data.copy_(weight.detach().T)
    layer.bias.data.copy_(bias.detach().reshape(-1))
    return layer


def stacked_grads(module):
    return [p.grad.clone() for p in module.flat_params()]


def loop_actor_grads(loop: LoopActor):
    """The per-agent gradients restacked in the stacked layout ``(N, in, out)``, ``(N, 1, out)``."""
    linears = [[m for m in net if isinstance(m, nn.Linear)] for net in loop.nets]
    return [g for k in range(len(linears[0])) for g in (torch.stack([lin[k].weight.grad.T for lin in linears]),
                                                        torch.stack([lin[k].bias.grad[None] for lin in linears]))]


def loop_critic_grads(loop: LoopCritic, stacked: Critic):
    """Branch gradients placed in the block-diagonal layout (zero off the blocks), then the head's."""
    n = len(loop.head)
    w = torch.zeros(n, stacked.obs_in + stacked.act_in, stacked.obs_hidden + stacked.act_hidden)
    for i in range(n):
        w[i, : stacked.obs_in, : stacked.obs_hidden] = loop.obs[i].weight.grad.T
        w[i, stacked.obs_in:, stacked.obs_hidden:] = loop.act[i].weight.grad.T
    b = torch.stack([torch.cat((loop.obs[i].bias.grad, loop.act[i].bias.grad))[None] for i in range(n)])
    heads = [[m for m in h if isinstance(m, nn.Linear)] for h in loop.head]
    rest = [g for k in range(len(heads[0])) for g in (
        torch.stack([h[k].weight.grad.T for h in heads]), torch.stack([h[k].bias.grad[None] for h in heads]))]
    return [w, b, *rest]


# ------------------------------------------------------------------------------------------------ helpers
def make(n_agents=2, **settings):
    env = ReachEnv(n_agents=n_agents, num_envs=1, seed=0)
    torch.manual_seed(0)
    return env, DDPGAgents(env, DDPGSettings(batch_size=32, **settings))


def batch(env, m=32, seed=1, terminated_every=5):
    g = torch.Generator().manual_seed(seed)
    n, d = env.n_agents, env.full_observation_spec_unbatched[AGENTS, "observation"].shape[-1]
    terminated = (torch.arange(m * n).view(m, n, 1) % terminated_every) == 0
    return (torch.randn(m, n, d, generator=g), torch.rand(m, n, 2, generator=g) * 2 - 1,
            torch.rand(m, n, 1, generator=g), torch.randn(m, n, d, generator=g), terminated)


def as_td(obs, action, reward, next_obs, terminated):
    m = obs.shape[0]
    return TensorDict({AGENTS: {"observation": obs, "action": action}, "next": {AGENTS: {
        "observation": next_obs, "reward": reward, "terminated": terminated, "done": terminated}}}, batch_size=[m])


def warm(agents, env, steps=3):
    """A few updates, so that targets differ from the online networks."""
    for k in range(steps):
        agents.update_tensors(*batch(env, seed=100 + k))


# --------------------------------------------------------------------------------------------- the networks
@pytest.mark.parametrize("centralised", [False, True])
def test_stacked_networks_equal_per_agent_loops(centralised):
    env, agents = make(n_agents=3, centralised=centralised)
    obs, action, *_ = batch(env)
    actor, critic = agents.actor.module, agents.critic.module
    torch.testing.assert_close(actor(obs), LoopActor(actor)(obs), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(critic(obs, action), LoopCritic(critic)(obs, action), rtol=1e-6, atol=1e-6)
    assert agents.act(obs[:5]).shape == (5, 3, 2) and not agents.act(obs).requires_grad
    torch.testing.assert_close(agents.act(obs), actor(obs))


def test_critic_branches_stay_block_diagonal():
    env, agents = make()
    warm(agents, env, steps=5)
    critic = agents.critic.module
    off = critic.branches.weight * (1 - critic.block_mask)
    assert torch.equal(off, torch.zeros_like(off))
    assert (critic.branches.weight * critic.block_mask).abs().min() >= 0 and critic.branches.weight.abs().sum() > 0


# ------------------------------------------------------------------------------------- the oracles
@pytest.mark.filterwarnings("ignore:No target network updater")
def test_iddpg_equals_torchrl_ddpgloss():
    """Same parameters and batch: the fused update's losses and gradients equal DDPGLoss's to 1e-6."""
    env, agents = make(update_order="simultaneous")
    warm(agents, env)
    actor, critic = LoopActor(agents.actor.module), LoopCritic(agents.critic.module)
    loss = DDPGLoss(KeyModule(actor, [(AGENTS, "observation")], ACTION),
                    KeyModule(critic, [(AGENTS, "observation"), ACTION], (AGENTS, "state_action_value")),
                    loss_function="smooth_l1", delay_actor=True, delay_value=True, reduction="none")
    loss.set_keys(reward=(AGENTS, "reward"), done=(AGENTS, "done"), terminated=(AGENTS, "terminated"),
                  state_action_value=(AGENTS, "state_action_value"))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=agents.settings.gamma)
    targets = (KeyModule(LoopActor(agents.actor_target), [], ACTION),
               KeyModule(LoopCritic(agents.critic_target), [], ACTION))
    loss.target_actor_network_params.update_(TensorDict.from_module(targets[0]))
    loss.target_value_network_params.update_(TensorDict.from_module(targets[1]))
    data = batch(env, seed=7)
    out = loss(as_td(*data))
    ref_actor, ref_critic = (out[k].reshape(-1, 2).mean(0) for k in ("loss_actor", "loss_value"))
    (ref_actor.sum() + ref_critic.sum()).backward()
    got_actor, got_critic = agents.update_tensors(*data)
    torch.testing.assert_close(got_actor, ref_actor, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(got_critic, ref_critic, rtol=1e-6, atol=1e-6)
    for got, ref in zip(stacked_grads(agents.actor.module), loop_actor_grads(actor)):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)
    for got, ref in zip(stacked_grads(agents.critic.module), loop_critic_grads(critic, agents.critic.module)):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)


def reference_losses(agents, loop_actor, loop_critic, loop_actor_t, loop_critic_t, data):
    """MADDPG / IDDPG by hand, one agent at a time: ``y_i = r_i + gamma (1 - d_i) Q'_i(x', mu'(o'))``,
    critic ``mean smooth_l1(Q_i(x, a), y_i)``, actor ``-mean Q_i(x, a_{-i}, mu_i(o_i))``."""
    obs, action, reward, next_obs, terminated = data
    gamma, n = agents.settings.gamma, obs.shape[1]
    with torch.no_grad():
        y = reward + gamma * (1 - terminated.float()) * loop_critic_t(next_obs, loop_actor_t(next_obs))
    critic, actor = [], []
    for i in range(n):
        critic.append(nn.functional.smooth_l1_loss(loop_critic(obs, action)[:, i], y[:, i]))
        own = action.clone()
        own[:, i] = loop_actor(obs)[:, i]
        q = loop_critic(obs, own)[:, i]
        actor.append(-q.mean())
    return torch.stack(actor), torch.stack(critic), y


@pytest.mark.parametrize("centralised", [False, True])
def test_update_equals_hand_written_reference(centralised):
    env, agents = make(update_order="simultaneous", centralised=centralised)
    warm(agents, env)
    loops = [LoopActor(agents.actor.module), LoopCritic(agents.critic.module), LoopActor(agents.actor_target),
             LoopCritic(agents.critic_target)]
    for p in loops[1].parameters():  # the actor loss must not reach the critic: only the critic loss feeds it
        p.register_hook(lambda g: g)
    data = batch(env, seed=3)
    ref_actor, ref_critic, _ = reference_losses(agents, *loops, data)
    ref_critic.sum().backward(retain_graph=True)
    critic_grads = loop_critic_grads(loops[1], agents.critic.module)
    for p in loops[0].parameters():
        p.grad = None
    ref_actor.sum().backward(inputs=list(loops[0].parameters()))
    got_actor, got_critic = agents.update_tensors(*data)
    torch.testing.assert_close(got_actor, ref_actor, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(got_critic, ref_critic, rtol=1e-6, atol=1e-6)
    for got, ref in zip(stacked_grads(agents.actor.module), loop_actor_grads(loops[0])):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)
    for got, ref in zip(stacked_grads(agents.critic.module), critic_grads):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("centralised", [False, True])
def test_td_target_matches_hand_computation(centralised):
    env, agents = make(centralised=centralised)
    warm(agents, env)
    obs, action, reward, next_obs, terminated = batch(env, seed=5, terminated_every=3)
    got = td_target(agents.actor_target.flat_params(), agents.critic_target.flat_params(), reward, next_obs,
                    terminated, agents.settings.gamma, centralised).transpose(0, 1)
    with torch.no_grad():
        q_next = LoopCritic(agents.critic_target)(next_obs, LoopActor(agents.actor_target)(next_obs))
    expected = reward + agents.settings.gamma * (1 - terminated.float()) * q_next
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-6)
    assert torch.equal(got[terminated], reward[terminated]) and terminated.any() and (~terminated).any()


@pytest.mark.parametrize("centralised", [False, True])
def test_actor_loss_of_agent_i_has_zero_gradient_on_agent_j(centralised):
    env, agents = make(n_agents=3, centralised=centralised)
    warm(agents, env)
    obs, action, *_ = batch(env, seed=9)
    params = agents.actor.module.flat_params()
    loss = actor_loss(params, [p.detach() for p in agents.critic.module.flat_params()], obs, action, centralised)
    for i in range(3):
        grads = torch.autograd.grad(loss[i], params, retain_graph=True)
        for j in range(3):
            norm = sum(g[j].abs().sum() for g in grads)
            assert (norm > 0) if i == j else (norm == 0), (i, j, float(norm))


@pytest.mark.parametrize("centralised", [False, True])
@pytest.mark.parametrize("loss_function", ["smooth_l1", "l2"])
def test_hand_written_backward_equals_autograd_critic_first(centralised, loss_function):
    """The update's gradients are autograd's on the loss definitions; the actor's on the updated critic."""
    env, a = make(centralised=centralised, loss_function=loss_function)
    warm(a, env)
    _, b = make(centralised=centralised, loss_function=loss_function)
    b.load_state_dict(a.state_dict())
    obs, action, reward, next_obs, terminated = batch(env, seed=17)
    reward = reward * 4  # TD errors on both sides of smooth L1's |Q - y| = 1 kink, so its clamp is exercised
    data = obs, action, reward, next_obs, terminated
    a.update_tensors(*data)
    critic = [p.detach().clone().requires_grad_() for p in b._critic_params]
    target = td_target(b.actor_target.flat_params(), b.critic_target.flat_params(), reward, next_obs, terminated,
                       b.settings.gamma, centralised)
    value = critic_loss(critic, b.critic.module.block_mask, obs, action, target, loss_function, centralised)
    with torch.no_grad():
        error = (critic_forward(critic, critic_inputs(obs, action.transpose(0, 1), centralised)) - target).abs()
    assert (error > 1).any() and (error < 1).any()
    for got, ref in zip(a._critic_grads, torch.autograd.grad(value.sum(), critic)):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-7)
    actor = [p.detach().clone().requires_grad_() for p in b._actor_params]
    updated_critic = [p.detach() for p in a._critic_params]
    for got, ref in zip(a._actor_grads, torch.autograd.grad(actor_loss(actor, updated_critic, obs, action,
                                                                       centralised).sum(), actor)):
        torch.testing.assert_close(got, ref, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("order", ["critic_first", "simultaneous"])
def test_update_order_decides_which_critic_the_actor_loss_reads(order):
    env, agents = make(update_order=order)
    warm(agents, env)
    actor_before, critic_before = copy.deepcopy(agents.actor.module), copy.deepcopy(agents.critic.module)
    data = batch(env, seed=11)
    got_actor, _ = agents.update_tensors(*data)
    critic = agents.critic.module if order == "critic_first" else critic_before
    with torch.no_grad():
        expected = -critic(data[0], actor_before(data[0])).mean(0).squeeze(-1)
    torch.testing.assert_close(got_actor, expected, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(agents.critic.module(data[0], data[1]), critic_before(data[0], data[1]))


def test_independent_agents_read_only_their_own_rows():
    """Per-agent replay: replacing agent 1's rows by other transitions leaves agent 0's update unchanged."""
    env, a = make()
    warm(a, env)
    _, b = make()
    b.load_state_dict(a.state_dict())
    data, other = batch(env, seed=13), batch(env, seed=14)
    mixed = [torch.stack((x[:, 0], y[:, 1]), dim=1) for x, y in zip(data, other)]
    la, lb = a.update_tensors(*data), b.update_tensors(*mixed)
    assert torch.equal(la[0][0], lb[0][0]) and torch.equal(la[1][0], lb[1][0])
    for p, q in zip(a.actor.module.flat_params() + a.critic.module.flat_params(),
                    b.actor.module.flat_params() + b.critic.module.flat_params()):
        assert torch.equal(p[0], q[0]) and not torch.equal(p[1], q[1])


def test_targets_move_a_polyak_step_toward_the_updated_online_networks():
    """``theta' <- 0.995 theta' + 0.005 theta`` after the Adam steps, by hand."""
    env, agents = make()
    warm(agents, env)
    assert agents.settings.polyak == 0.995
    before = [p.clone() for p in agents._target_params[0] + agents._target_params[1]]
    agents.update_tensors(*batch(env, seed=21))
    online = agents._actor_params + agents._critic_params
    for target, old, new in zip(agents._target_params[0] + agents._target_params[1], before, online):
        torch.testing.assert_close(target, 0.995 * old + 0.005 * new, rtol=1e-6, atol=1e-7)
        assert not torch.equal(target, old)


def test_polyak_update_weights_the_target_by_polyak():
    target, online = [torch.tensor([1.0, -2.0])], [torch.tensor([3.0, 2.0])]
    polyak_update(target, online, 0.75)
    torch.testing.assert_close(target[0], torch.tensor([0.75 * 1 + 0.25 * 3, 0.75 * -2 + 0.25 * 2]))


# ------------------------------------------------------------------------------------- checkpoints, seeds
def test_state_dict_resumes_bit_identically(tmp_path):
    env, a = make(centralised=True)
    warm(a, env)
    torch.save(a.state_dict(), tmp_path / "agents.pt")
    _, b = make(centralised=True)
    b.load_state_dict(torch.load(tmp_path / "agents.pt", weights_only=True))
    for k in range(3):
        la, lb = a.update_tensors(*batch(env, seed=20 + k)), b.update_tensors(*batch(env, seed=20 + k))
        assert all(torch.equal(x, y) for x, y in zip(la, lb))
    for x, y in zip(a.state_dict()["critic"].values(), b.state_dict()["critic"].values()):
        assert torch.equal(x, y)


def test_a_learner_loaded_from_another_owns_its_state():
    """``b.load_state_dict(a.state_dict())`` copies: b's updates leave a's weights, Adam moments and steps alone."""
    env, a = make()
    warm(a, env)
    _, b = make()
    b.load_state_dict(a.state_dict())
    before = copy.deepcopy(a.state_dict())
    warm(b, env)
    after = a.state_dict()
    for part in ("actor", "critic", "actor_target", "critic_target"):
        assert all(torch.equal(x, after[part][k]) for k, x in before[part].items()), part
    for part in ("actor_optimiser", "critic_optimiser"):
        for index, state in before[part]["state"].items():
            assert all(torch.equal(x, after[part]["state"][index][k]) for k, x in state.items()), (part, index)
    assert float(after["actor_optimiser"]["state"][0]["step"]) == 3
    assert float(b.state_dict()["actor_optimiser"]["state"][0]["step"]) == 6


def test_deepcopy_is_refused_with_the_way_out():
    _, agents = make()
    with pytest.raises(TypeError, match="load_state_dict"):
        copy.deepcopy(agents)


def test_same_seed_same_update_and_update_reads_the_td():
    env, a = make()
    _, b = make()
    data = batch(env)
    assert all(torch.equal(x, y) for x, y in zip(a.update_tensors(*data), b.update(as_td(*data))))


# -------------------------------------------------------------------------------------- protocol switches
def test_thesis_code_init_reproduces_the_original_ranges():
    env, agents = make(init="thesis_code")
    _, default = make()

    def check(weight, bias, w_bound, b_bound):
        for x, bound in ((weight, w_bound), (bias, b_bound)):
            assert x.abs().max() <= bound and (x.numel() < 100 or x.abs().max() > 0.9 * bound)

    layers = list(agents.actor.module.layers)
    for layer in layers[:-1]:  # hidden: U(1/sqrt(out_features)), bias U(1/sqrt(in_features))
        check(layer.weight, layer.bias, layer.weight.shape[2] ** -0.5, layer.weight.shape[1] ** -0.5)
    check(layers[-1].weight, layers[-1].bias, 3e-3, layers[-1].weight.shape[1] ** -0.5)
    critic = agents.critic.module
    w_obs, w_act = critic.branch_weights()
    b = critic.branches.bias
    check(w_obs, b[..., : critic.obs_hidden], critic.obs_hidden ** -0.5, critic.obs_in ** -0.5)
    check(w_act, b[..., critic.obs_hidden:], critic.act_hidden ** -0.5, critic.act_in ** -0.5)
    for layer in critic.head[:-1]:
        check(layer.weight, layer.bias, layer.weight.shape[2] ** -0.5, layer.weight.shape[1] ** -0.5)
    check(critic.head[-1].weight, critic.head[-1].bias, 3e-3, critic.head[-1].weight.shape[1] ** -0.5)
    assert layers[-1].bias.abs().max() > 3e-3  # PyTorch's default bias, not the weights' U(3e-3)
    # the default differs: hidden weights U(1/sqrt(in)), the output bias U(3e-3)
    first = default.actor.module.layers[0].weight
    assert first.abs().max() > 128 ** -0.5 and default.actor.module.layers[-1].bias.abs().max() <= 3e-3


class ZeroLayer(TensorDictModuleBase):
    """A stand-in safety layer: it replaces every action by zero and records a correction."""

    def __init__(self):
        super().__init__()
        self.in_keys = [ACTION]
        self.out_keys = [ACTION, (AGENTS, "action_proposed"), (AGENTS, "safety", "correction")]

    def forward(self, td):
        mu = td.get(ACTION)
        td.set((AGENTS, "action_proposed"), mu)
        td.set(ACTION, torch.zeros_like(mu))
        return td.set((AGENTS, "safety", "correction"), mu.norm(dim=-1, keepdim=True))


@pytest.mark.parametrize("random_start", ["through_policy", "direct"])
def test_random_start_direct_skips_noise_and_layer(random_start):
    env, agents = make(random_start=random_start, noise_std=0.5)
    td = TensorDict({AGENTS: {"observation": torch.zeros(4000, 2, 10)}}, batch_size=[4000])
    out = agents.policy(ZeroLayer())(td.clone())
    action = out[ACTION]
    if random_start == "direct":  # executed as drawn: uniform, unclipped by noise, untouched by the layer
        assert action.abs().max() < 1 and abs(action.abs().mean() - 0.5) < 0.02
        assert torch.equal(out[AGENTS, "action_proposed"], action)
        assert torch.equal(out[AGENTS, "safety", "correction"], torch.zeros(4000, 2, 1))
    else:
        assert torch.equal(action, torch.zeros_like(action)) and out[AGENTS, "safety", "correction"].max() > 0
    raw = agents.policy()(td.clone())[ACTION]  # no layer: noise of std 0.5 clips some actions to the bounds
    assert ((raw.abs() == 1).float().mean() > 0.05) == (random_start == "through_policy")
    agents.start.random.fill_(False)  # after the start steps the layer acts in both modes
    assert torch.equal(agents.policy(ZeroLayer())(td.clone())[ACTION], torch.zeros_like(action))


# -------------------------------------------------------------------------------------------- settings
@pytest.mark.parametrize("field, value", [("update_order", "actor_first"), ("init", "xavier"),
                                          ("random_start", "never"), ("replay", "sharded"), ("loss_function", "l1")])
def test_bad_choice_is_a_clear_error(field, value):
    with pytest.raises(ValueError, match=f"unknown algo.{field} '{value}'; allowed: "):
        DDPGSettings(**{field: value})


def test_per_agent_replay_needs_independent_learners():
    assert DDPGSettings(replay="per_agent").replay == "per_agent"
    with pytest.raises(ValueError, match="algo.replay='per_agent' needs algo.centralised=false"):
        DDPGSettings(centralised=True, replay="per_agent")


@pytest.mark.parametrize("algo", ["iddpg", "maddpg"])
def test_algo_yaml_defaults_match_the_library(algo):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"algo={algo}"])
    settings, default = instantiate(cfg.algo), DDPGSettings()
    for name in DDPGSettings.__dataclass_fields__:
        if name != "centralised":
            got, want = getattr(settings, name), getattr(default, name)
            assert (list(got) if isinstance(got, (list, tuple)) else got) == (
                list(want) if isinstance(want, (list, tuple)) else want), name
    assert settings.centralised == (algo == "maddpg")


def test_protocol_switches_run_through_the_trainer(tmp_path):
    """The code-protocol learner switches compose, and the direct start keeps the collector's keys stable."""

    from safe_marl.algorithms import DirectStart
    from safe_marl.training import read_metrics

    import safe_marl.run as train_script  # the composition root (scripts/train.py runs it)
    overrides = ["safety=rsgsm", "algo.random_start=direct", "algo.init=thesis_code", "algo.update_order=simultaneous",
                 "train.epochs=1", "train.steps_per_epoch=200", "train.eval_steps=30", "train.eval_envs=2",
                 "algo.start_steps=80", "algo.update_after=60", "algo.batch_size=32", "algo.buffer_size=1000",
                 "train.log_every=50", "env.num_envs=4", "env.max_steps=25", "logger=none", "progress=false",
                 "safety.pretrain.epochs=1", "safety.pretrain.steps_per_epoch=200", "safety.pretrain.eval_steps=50"]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    _, trainer = train_script.train(cfg, tmp_path, "switches")
    assert isinstance(trainer.agents.policy(trainer.safety)[-1], DirectStart) and trainer.counters["updates"] > 0
    assert trainer.path.direct_start  # the lean step path executes the start steps' actions as drawn
    records = read_metrics(tmp_path)
    rates = [r["safety/correction_rate"] for r in records if "safety/correction_rate" in r]
    assert rates and rates[0] == 0  # the first window is all direct random steps: nothing was corrected

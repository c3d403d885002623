"""A small TorchRL multi-agent env that is not the arena: N point masses in ``[0, 1]^A`` reach a target.

It meets the safe env contract (``safe_marl.contract``) with its own sizes: state ``(x, v)`` ``S = 2A``, action
a velocity ``A`` (any ``A >= 1``, bounded ``[-action_bound, action_bound]``, default 1), signals ``K = 2A + (N - 1)``: the box rows
``margin - x_d`` and ``x_d - (1 - margin)`` per dim, then ``sep - |x_i - x_r|`` per rival (Euclidean). Cost: the
signals violated. An agent that leaves ``[0, 1]^A`` ends the episode. The keyword ``breaks`` removes or bends
one part of the contract, for the checker's tests.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from safe_marl.contract import SafetyMetadata, rival_index

BREAKS = ("missing_state", "missing_constraint", "missing_cost", "unbounded_action", "cost_size",
          "agent_counts", "state_rank", "metadata_flags", "metadata_type")


class ToyReach(EnvBase):
    """``num_envs`` envs of ``n_agents`` masses in ``action_dim`` dims; entries ``(B, N, ...)``."""

    batch_locked = True

    def __init__(self, n_agents: int = 2, action_dim: int = 3, num_envs: int = 4, dt: float = 0.05,
                 sep: float = 0.15, margin: float = 0.05, max_steps: int = 40, seed: int | None = 0,
                 device: str = "cpu", breaks: str | None = None, action_bound: float | tuple[float, ...] = 1.0):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.n_agents, self.action_dim, self.num_envs = n_agents, action_dim, num_envs
        self.dt, self.sep, self.margin, self.max_steps, self.breaks = dt, sep, margin, max_steps, breaks
        self.n_signals = 2 * action_dim + n_agents - 1
        # one bound for every dim, or one per dim
        self.action_bound = torch.as_tensor(action_bound, dtype=torch.float32).expand(action_dim).clone()
        self._init = dict(action_bound=action_bound, n_agents=n_agents, action_dim=action_dim, dt=dt, sep=sep,
                          margin=margin, max_steps=max_steps, device=device)
        self.rivals = rival_index(n_agents)
        self._rng = torch.Generator().manual_seed(0 if seed is None else seed)
        B, N, A, K = num_envs, n_agents, action_dim, self.n_signals
        agents = lambda **specs: Composite(**specs, shape=(B, N))
        observation = {"observation": Unbounded((B, N, 2 * A + A)), "state": Unbounded((B, N, 2 * A)),
                       "constraint": Unbounded((B, N, K))}
        reward = {"reward": Unbounded((B, N, 1)), "cost": Unbounded((B, N, 1))}
        action = Bounded(-self.action_bound.expand(B, N, A), self.action_bound.expand(B, N, A), (B, N, A))
        if breaks == "missing_state":
            del observation["state"]
        if breaks == "missing_constraint":
            del observation["constraint"]
        if breaks == "missing_cost":
            del reward["cost"]
        if breaks == "unbounded_action":
            action = Unbounded((B, N, A))
        if breaks == "cost_size":
            reward["cost"] = Unbounded((B, N, 2))
        if breaks == "state_rank":
            observation["state"] = Unbounded((B, N, 2, A))
        self.observation_spec = Composite(agents=agents(**observation), shape=(B,))
        self.action_spec = Composite(agents=agents(action=action), shape=(B,))
        if breaks == "agent_counts":  # the reward group has one agent more than the others
            reward = {k: Unbounded((B, N + 1, v.shape[-1])) for k, v in reward.items()}
            self.reward_spec = Composite(agents=Composite(**reward, shape=(B, N + 1)), shape=(B,))
        else:
            self.reward_spec = Composite(agents=agents(**reward), shape=(B,))
        flag = lambda *shape: Categorical(2, shape=shape, dtype=torch.bool)
        self.done_spec = Composite(done=flag(B, 1), terminated=flag(B, 1), truncated=flag(B, 1), shape=(B,))

    @property
    def safety_metadata(self):
        if self.breaks == "metadata_flags":
            return SafetyMetadata(hard=(True,))
        if self.breaks == "metadata_type":
            return {"hard": (True,) * self.n_signals}
        return SafetyMetadata(hard=(True,) * (2 * self.action_dim) + (False,) * (self.n_agents - 1),
                              position_dim=self.action_dim, make_env=self.make_env)

    def make_env(self, num_envs: int, seed: int) -> ToyReach:
        """A fresh env of the same task (what pre-training collects from)."""
        return ToyReach(**self._init, num_envs=num_envs, seed=seed)

    # ---------------------------------------------------------------------------------------------- dynamics
    def _signals(self, x):
        lo, hi = self.margin - x, x - (1.0 - self.margin)
        box = torch.stack((lo, hi), -1).flatten(-2)  # (B, N, 2A): per dim, low then high
        if self.n_agents == 1:
            return box
        gap = (x.unsqueeze(-2) - x[:, self.rivals]).norm(dim=-1)  # (B, N, N - 1)
        return torch.cat((box, self.sep - gap), -1)

    def _observe(self):
        x, v, goal = self._x, self._v, self._goal
        td = {"observation": torch.cat((x, v, goal.unsqueeze(1).expand_as(x)), -1),
              "state": torch.cat((x, v), -1), "constraint": self._signals(x)}
        return td

    def _reset(self, tensordict=None, **kwargs):
        B, N, A = self.num_envs, self.n_agents, self.action_dim
        mask = torch.ones(B, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(B)
        if not hasattr(self, "_x"):
            self._x, self._v = torch.zeros(B, N, A), torch.zeros(B, N, A)
            self._goal, self._t = torch.zeros(B, A), torch.zeros(B, dtype=torch.long)
        # spread along a diagonal, jittered, so agents start separated and inside the margins
        start = torch.linspace(0.2, 0.8, N).view(1, N, 1).expand(B, N, A)
        jitter = (torch.rand(B, N, A, generator=self._rng) - 0.5) * 0.05
        self._x = torch.where(mask.view(B, 1, 1), start + jitter, self._x)
        self._v = torch.where(mask.view(B, 1, 1), torch.zeros_like(self._v), self._v)
        self._goal = torch.where(mask.view(B, 1), torch.rand(B, A, generator=self._rng) * 0.6 + 0.2, self._goal)
        self._t = torch.where(mask, torch.zeros_like(self._t), self._t)
        flags = torch.zeros(B, 1, dtype=torch.bool)
        return TensorDict({"agents": TensorDict(self._observe(), (B, N)), "done": flags, "terminated": flags,
                           "truncated": flags}, (B,))

    def _step(self, tensordict):
        B, N = self.num_envs, self.n_agents
        a = torch.maximum(torch.minimum(tensordict["agents", "action"], self.action_bound), -self.action_bound)
        self._v, self._x = a, self._x + self.dt * a
        self._t = self._t + 1
        obs = self._observe()
        reward = -(self._x - self._goal.unsqueeze(1)).norm(dim=-1, keepdim=True)
        cost = (obs["constraint"] > 0).sum(-1, keepdim=True).float()
        out = ((self._x < 0) | (self._x > 1)).flatten(1).any(-1, keepdim=True)
        truncated = (self._t >= self.max_steps).view(B, 1) & ~out
        agents = TensorDict({**obs, "reward": reward, "cost": cost}, (B, N))
        return TensorDict({"agents": agents, "done": out | truncated, "terminated": out, "truncated": truncated},
                          (B,))

    def _set_seed(self, seed):
        self._rng.manual_seed(0 if seed is None else int(seed))

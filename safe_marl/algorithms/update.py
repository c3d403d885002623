"""The DDPG / MADDPG losses of every agent at once, as pure functions on stacked weights.

Batches are batch-major as sampled, ``(M, N, f)``; networks run agent-major ``(N, M, f)`` (see
:mod:`safe_marl.algorithms.nets`). Every function returns one value per agent, ``(N,)``, so the sum over agents
gives each agent's parameters exactly its own gradient. With agent ``i``'s rows ``(o_i, a_i, r_i, o'_i, d_i)``:

- TD target: ``y_i = r_i + gamma (1 - d_i) Q'_i(x', mu'(o'))`` with the target networks, no gradient.
- Critic: ``L_i = mean_batch loss(Q_i(x, a), y_i)`` (smooth L1 or squared error).
- Actor: ``J_i = -mean_batch Q_i(x, a_1, .., mu_i(o_i), .., a_N)``: agent i's *own* critic only; the rivals'
  actions are the batch's (MADDPG, Lowe et al. 2017). For independent DDPG ``Q_i`` reads ``(o_i, mu_i(o_i))``.

Here ``x`` is ``o_i`` (independent) or every agent's observation (centralised).

The Lagrangian learner stacks a cost critic ``Q^c_i`` under each reward critic (``heads=2``, see
:class:`~safe_marl.algorithms.nets.Critic`): its rows are the reward rows repeated, its TD target
``y^c_i = c_i + gamma_c (1 - d_i) Q^c'_i(x', mu'(o'))`` and loss as above (values ``(2 N,)``: reward critics
first; the cost critics may have their own loss), and the actor maximises ``Q_i - lambda_i Q^c_i``, or
``(Q_i - lambda_i Q^c_i) / (1 + lambda_i)`` (``normalise``). Independent learners never mix
agents' rows, so each agent's row may come from another transition (per-agent replay); the centralised critic
reads a joint transition.

The losses here are differentiable (autograd) and define the update: :class:`~safe_marl.algorithms.DDPGAgents`
computes their gradients with the hand-written passes of :mod:`~safe_marl.algorithms.backprop`, and the tests
hold the two equal. Pass :func:`actor_loss` detached critic weights (``critic_frozen``) so that its backward
computes no critic weight gradients.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from safe_marl.algorithms.nets import actor_forward, critic_forward, tile_heads

DISTANCES = {"smooth_l1": F.smooth_l1_loss, "l2": F.mse_loss}


def critic_inputs(obs: Tensor, action: Tensor, centralised: bool, heads: int = 1) -> Tensor:
    """The critics' input ``[obs_in, act_in]``, agent-major.

    Args:
        obs: ``(M, N, obs_dim)`` batch-major.
        action: ``(N, M, act_dim)`` agent-major.
        centralised: every critic reads the joint ``(o_1..o_N, a_1..a_N)``.
        heads: critics per agent (the rows repeated for each).

    Returns:
        ``(H N, M, obs_dim + act_dim)``, or ``(H N, M, N (obs_dim + act_dim))`` (one joint row, shared) if
        centralised.
    """
    if not centralised:
        return tile_heads(torch.cat((obs.transpose(0, 1), action), dim=-1), heads)
    joint = torch.cat((obs.flatten(1), action.transpose(0, 1).flatten(1)), dim=-1)
    return joint.expand(heads * action.shape[0], -1, -1)


def own_action_inputs(obs: Tensor, action: Tensor, mu: Tensor, centralised: bool, heads: int = 1) -> Tensor:
    """The actor-loss input of critic ``i``: agent i's action replaced by ``mu_i(o_i)``, the rivals' from the batch.

    Args:
        obs: ``(M, N, obs_dim)``; action: the batch's ``(M, N, act_dim)``; mu: ``(N, M, act_dim)`` agent-major.
        heads: as :func:`critic_inputs`.

    Returns:
        as :func:`critic_inputs`; centralised rows differ per critic here.
    """
    if not centralised:
        return tile_heads(torch.cat((obs.transpose(0, 1), mu), dim=-1), heads)
    n = mu.shape[0]
    own = torch.eye(n, dtype=torch.bool, device=mu.device).view(n, 1, n, 1)
    joint = torch.where(own, mu.transpose(0, 1).unsqueeze(0), action.detach().unsqueeze(0))  # (N, M, N, act_dim)
    return tile_heads(torch.cat((obs.flatten(1).expand(n, -1, -1), joint.flatten(2)), dim=-1), heads)


@torch.no_grad()
def td_target(actor_target: Sequence[Tensor], critic_target: Sequence[Tensor], reward: Tensor, next_obs: Tensor,
              terminated: Tensor, gamma: float | Tensor, centralised: bool, heads: int = 1) -> Tensor:
    """``y = r + gamma (1 - terminated) Q'(x', mu'(o'))`` agent-major ``(H N, M, 1)``.

    Args:
        reward: ``(M, H N, 1)`` (each head's per-step reward or cost, head-major); next_obs: ``(M, N, obs_dim)``;
            terminated: ``(M, H N, 1)`` bool.
        gamma: a number, or one per critic ``(H N, 1, 1)``.
    """
    next_action = actor_forward(actor_target, next_obs.transpose(0, 1))
    next_q = critic_forward(critic_target, critic_inputs(next_obs, next_action, centralised, heads))
    discount = torch.where(terminated.transpose(0, 1), 0.0, gamma)
    return torch.addcmul(reward.transpose(0, 1), discount, next_q)


def critic_loss(critic: Sequence[Tensor], block_mask: Tensor, obs: Tensor, action: Tensor, target: Tensor,
                loss_function: str, centralised: bool, heads: int = 1, cost_loss_function: str | None = None) -> Tensor:
    """``L_i = mean_batch loss(Q_i(x, a), y_i)`` ``(H N,)``; ``target`` ``(H N, M, 1)`` from :func:`td_target`.

    ``block_mask``: the critic's (see :class:`~safe_marl.algorithms.nets.Critic`). ``cost_loss_function``: the
    cost heads' loss (rows ``N:``), ``None`` for ``loss_function``.
    """
    q = critic_forward(critic, critic_inputs(obs, action.transpose(0, 1), centralised, heads), block_mask)
    if heads == 1 or cost_loss_function in (None, loss_function):
        return DISTANCES[loss_function](q, target, reduction="none").mean((1, 2))
    n = q.shape[0] // heads
    return torch.cat([DISTANCES[loss](q[rows], target[rows], reduction="none").mean((1, 2))
                      for rows, loss in ((slice(n), loss_function), (slice(n, None), cost_loss_function))])


def actor_loss(actor: Sequence[Tensor], critic_frozen: Sequence[Tensor], obs: Tensor, action: Tensor,
               centralised: bool, multiplier: Tensor | None = None, normalise: bool = False) -> Tensor:
    """``J_i = -mean_batch Q_i(x, a_{-i}, mu_i(o_i))`` ``(N,)``; ``action`` ``(M, N, act_dim)`` gives the rivals'.

    With ``multiplier`` ``lambda (N,)`` the critic is the two-head one and
    ``J_i = mean_batch (-Q_i + lambda_i Q^c_i)``, divided by ``1 + lambda_i`` if ``normalise``.
    """
    mu = actor_forward(actor, obs.transpose(0, 1))
    heads = 1 if multiplier is None else 2
    q = critic_forward(critic_frozen, own_action_inputs(obs, action, mu, centralised, heads)).mean((1, 2))
    if multiplier is None:
        return q.neg()
    n = mu.shape[0]
    objective = multiplier * q[n:] - q[:n]
    return objective / (1.0 + multiplier) if normalise else objective


@torch.no_grad()
def polyak_update(target: list[Tensor], online: list[Tensor], polyak: float) -> None:
    """``theta' <- polyak theta' + (1 - polyak) theta`` for every tensor, in one foreach call."""
    torch._foreach_lerp_(target, online, 1.0 - polyak)

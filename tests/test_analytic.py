"""The analytic signal model is the arena's exact linearisation (while no coordinate difference flips sign)."""

import pytest
import torch

from safe_marl.envs.geometry import ArenaGeometry, rival_index
from safe_marl.envs.params import ArenaParams
from safe_marl.safety.analytic import AnalyticSignalModel, exact_signal_gradients


@pytest.mark.parametrize("n_agents", [1, 2, 3, 5, 8])
def test_prediction_is_exact_without_sign_flips(n_agents):
    gen = torch.Generator().manual_seed(n_agents)
    params = ArenaParams(n_agents=n_agents, dt=0.02)
    geometry = ArenaGeometry(params)
    pos = 0.1 + 0.8 * torch.rand(2048, n_agents, 2, generator=gen)
    action = 2 * torch.rand(2048, n_agents, 2, generator=gen) - 1
    after = pos + params.dt * action
    rivals = rival_index(n_agents)
    flipped = ((pos.unsqueeze(-2) - pos[:, rivals]).sign() != (after.unsqueeze(-2) - after[:, rivals]).sign())
    keep = ~flipped.flatten(1).any(1)
    model = AnalyticSignalModel("rgsm", n_agents, params.dt)
    state = torch.cat((pos, torch.zeros_like(pos)), dim=-1)
    predicted = model.predict(state, geometry.signals(pos), action)
    assert keep.sum() > 500
    torch.testing.assert_close(predicted[keep], geometry.signals(after)[keep], atol=1e-6, rtol=0)


def test_gradients_by_hand_for_two_agents():
    pos = torch.tensor([[[0.3, 0.5], [0.6, 0.5]]])  # agent 0 left of agent 1, same y (a tie)
    g, g_rival = exact_signal_gradients(pos, dt=0.01)
    assert g.shape == (1, 2, 6, 2) and g_rival.shape == (1, 2, 6, 2)
    torch.testing.assert_close(g[0, 0, :4], 0.01 * torch.tensor([[-1.0, 0], [0, -1], [1, 0], [0, 1]]))
    # separation along x: 0.1 - |x0 - x1| with x0 < x1: moving agent 0 right (towards 1) raises it
    torch.testing.assert_close(g[0, 0, 4], torch.tensor([0.01, 0.0]))
    torch.testing.assert_close(g_rival[0, 0, 4], torch.tensor([-0.01, 0.0]))
    # the y tie separates the pair in opposite directions
    assert g[0, 0, 5, 1] == -g[0, 1, 5, 1] != 0
    assert (g_rival[:, :, :4] == 0).all()


def test_kinds_choose_the_terms():
    state = torch.rand(4, 3, 4)
    assert AnalyticSignalModel("rsgsm", 3, 0.01)(state)[1] is None
    assert AnalyticSignalModel("rgsm", 3, 0.01)(state)[1].shape == (4, 3, 8, 4)
    with pytest.raises(ValueError, match="unknown safety model 'bogus'"):
        AnalyticSignalModel("bogus", 3, 0.01)

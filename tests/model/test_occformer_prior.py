"""MS-OccFormer's trajectory prior: the separable (row x column) evaluation equals the direct
mixture over every cell, and its bumps sit on the predicted positions."""
from __future__ import annotations

import math

import torch

from hpp.model import get_model_config
from hpp.model.fusion import grid_cell_positions
from hpp.model.ms_occformer import MSOccFormer


def _direct_prior(cfg, traj, scores, size):
    """``log(1e-4 + sum_m p_m exp(-|c - y|^2 / 2 s^2))`` with an explicit (B, N, M, T, H, W) tensor."""
    cells = grid_cell_positions(cfg, (cfg.grid_height, cfg.grid_width))                 # (H, W, 2)
    prob = scores.softmax(-1)
    spread = (0.5 * (size[..., 0] * size[..., 1]).clamp(min=0).sqrt()).clamp(min=0.5)
    d2 = (cells[None, None, None, None] - traj[..., None, None, :]).pow(2).sum(-1)      # (B, N, M, T, H, W)
    bump = torch.exp(-d2 / (2 * spread[:, :, None, None, None, None] ** 2))
    mixture = (bump * prob[..., None, None, None]).sum(2)                                 # (B, N, T, H, W)
    return torch.log(mixture + 1e-4).permute(0, 2, 1, 3, 4)                               # (B, T, N, H, W)


def test_separable_prior_equals_the_direct_mixture():
    cfg = get_model_config("tiny")
    occ = MSOccFormer(cfg)
    g = torch.Generator().manual_seed(0)
    b, n, m, t = 2, cfg.num_agents, cfg.num_modes, cfg.num_occ_frames
    traj = torch.randn(b, n, m, t, 2, generator=g) * 12
    scores = torch.randn(b, n, m, generator=g)
    size = torch.rand(b, n, 2, generator=g) * 5
    size[0, 0] = 0.0                                      # degenerate box: the 0.5 m floor applies
    fast = occ.trajectory_prior(traj, scores, size)
    assert fast.shape == (b, t, n, cfg.grid_height, cfg.grid_width)
    torch.testing.assert_close(fast, _direct_prior(cfg, traj, scores, size), rtol=1e-5, atol=1e-5)


def test_prior_peaks_at_the_predicted_cell():
    cfg = get_model_config("tiny")
    occ = MSOccFormer(cfg)
    m, t = cfg.num_modes, cfg.num_occ_frames
    traj = torch.zeros(1, 1, m, t, 2)
    traj[..., 0], traj[..., 1] = 6.0, -4.0               # every mode at x = 6 m ahead, y = 4 m right
    scores = torch.zeros(1, 1, m)
    prior = occ.trajectory_prior(traj, scores, torch.tensor([[[4.5, 2.0]]]))[0, 0, 0]   # (H, W)
    row, col = divmod(int(prior.argmax()), cfg.grid_width)
    assert abs(row - (cfg.ego_row - 6.0 * cfg.pixels_per_meter)) <= 1
    assert abs(col - (cfg.ego_col + 4.0 * cfg.pixels_per_meter)) <= 1
    assert math.isclose(float(prior.max()), math.log(1 + 1e-4), abs_tol=0.05)   # the bump is ~1 there
    assert float(prior.min()) < math.log(2e-4)                                    # and ~eps far away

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
    cells = grid_cell_positions(cfg, (cfg.grid_height, cfg.grid_width))  # (H, W, 2)
    prob = scores.softmax(-1)
    spread = (0.5 * (size[..., 0] * size[..., 1]).clamp(min=0).sqrt()).clamp(min=0.5)
    d2 = (cells[None, None, None, None] - traj[..., None, None, :]).pow(2).sum(-1)  # (B, N, M, T, H, W)
    bump = torch.exp(-d2 / (2 * spread[:, :, None, None, None, None] ** 2))
    mixture = (bump * prob[..., None, None, None]).sum(2)  # (B, N, T, H, W)
    return torch.log(mixture + 1e-4).permute(0, 2, 1, 3, 4)  # (B, T, N, H, W)


def _random_modes(cfg, seed: int, b: int = 2):
    """Random ``traj (B, N, M, T_occ, 2)`` within ~12 m, score logits and box sizes (up to 5 m)."""
    g = torch.Generator().manual_seed(seed)
    n, m, t = cfg.num_agents, cfg.num_modes, cfg.num_occ_frames
    return (
        torch.randn(b, n, m, t, 2, generator=g) * 12,
        torch.randn(b, n, m, generator=g),
        torch.rand(b, n, 2, generator=g) * 5,
    )


def test_separable_prior_equals_the_direct_mixture():
    cfg = get_model_config("tiny")
    occ = MSOccFormer(cfg)
    traj, scores, size = _random_modes(cfg, 0)
    b, n, t = 2, cfg.num_agents, cfg.num_occ_frames
    size[0, 0] = 0.0  # degenerate box: the 0.5 m floor applies
    fast = occ.trajectory_prior(traj, scores, size)
    assert fast.shape == (b, t, n, cfg.grid_height, cfg.grid_width)
    torch.testing.assert_close(fast, _direct_prior(cfg, traj, scores, size), rtol=1e-5, atol=1e-5)


def test_prior_peaks_at_the_predicted_cell():
    cfg = get_model_config("tiny")
    occ = MSOccFormer(cfg)
    m, t = cfg.num_modes, cfg.num_occ_frames
    traj = torch.zeros(1, 1, m, t, 2)
    traj[..., 0], traj[..., 1] = 6.0, -4.0  # every mode at x = 6 m ahead, y = 4 m right
    scores = torch.zeros(1, 1, m)
    prior = occ.trajectory_prior(traj, scores, torch.tensor([[[4.5, 2.0]]]))[0, 0, 0]  # (H, W)
    row, col = divmod(int(prior.argmax()), cfg.grid_width)
    assert abs(row - (cfg.ego_row - 6.0 * cfg.pixels_per_meter)) <= 1
    assert abs(col - (cfg.ego_col + 4.0 * cfg.pixels_per_meter)) <= 1
    assert math.isclose(float(prior.max()), math.log(1 + 1e-4), abs_tol=0.05)  # the bump is ~1 there
    assert float(prior.min()) < math.log(2e-4)  # and ~eps far away


def test_mask_priors_are_the_mixture_max_pooled_to_each_scale():
    cfg = get_model_config("tiny")
    occ = MSOccFormer(cfg)
    mixture = occ.trajectory_mixture(*_random_modes(cfg, 1))
    b, n, t = 2, cfg.num_agents, cfg.num_occ_frames
    priors = occ.mask_priors(mixture)
    assert len(priors) == cfg.occ_scales
    for level, prior in enumerate(priors):
        h, w = cfg.scale_hw(level)
        fh, fw = cfg.grid_height // h, cfg.grid_width // w
        # Each coarse cell's value: the largest mixture value among its fh x fw pixels.
        blocks = mixture.reshape(b, t, n, h, fh, w, fw).amax(dim=(4, 6))  # (B, T, N, h, w)
        assert prior.shape == (b, t, h, w, n)
        torch.testing.assert_close(prior, torch.log(blocks + 1e-4).permute(0, 1, 3, 4, 2))


def test_mask_prior_enters_every_head_with_its_scale_weight_and_offset(make_batch):
    """At the first frame the coarsest head sees the same queries with or without the prior, so
    the two models' head logits differ by exactly w_0 * prior_0 + b_0; the switch off removes the
    parameters (old checkpoints load with it off, see hpp.inference.LATER_SWITCHES)."""
    from hpp.model import HPP
    from hpp.model.config import get_data_config
    from tests.helpers.model import shared_state

    dc = get_data_config("tiny")
    cfg = get_model_config("tiny", dc, dropout=0.0)
    torch.manual_seed(0)
    with_prior, without = HPP(cfg).eval(), HPP(cfg.with_(occ_mask_prior=False)).eval()
    assert not hasattr(without.occformer, "mask_prior_weight")
    shared_state(with_prior, without)
    occ = with_prior.occformer
    with torch.no_grad():
        occ.mask_prior_weight.copy_(torch.tensor([1.7, 0.8, 1.2]))
        occ.mask_prior_bias.copy_(torch.tensor([0.4, -0.3, 0.2]))
    batch = make_batch(dc, 2, 3)
    with torch.no_grad():
        a, z = with_prior(batch), without(batch)
        # The prior the first model used, from its level-0 trajectories and scores.
        traj_occ = a.trajectories[0].index_select(3, with_prior.occ_index)
        size = batch.agent_history[:, :, -1, 6:8]
        prior0 = occ.mask_priors(occ.trajectory_mixture(traj_occ, a.scores[0], size))[0]
    expected = z.mask_head_logits[0][:, 0] + 1.7 * prior0[:, 0] + 0.4
    torch.testing.assert_close(a.mask_head_logits[0][:, 0], expected, rtol=1e-4, atol=1e-4)
    # Where an agent is headed the coarse prior is near log 1, elsewhere near log 1e-4.
    valid = batch.agent_valid[:, None, None, None, :].expand_as(prior0)
    assert float(prior0[valid].max()) > -1.0 and float(prior0[valid].min()) < -8.0
    assert not torch.allclose(a.mask_head_logits[2], z.mask_head_logits[2])

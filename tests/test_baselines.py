"""Constant-velocity baselines on hand-built batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hpp.baselines import (
    constant_velocity_flow,
    constant_velocity_occupancy,
    constant_velocity_plan,
    constant_velocity_predictions,
    mode_speed_factors,
)
from hpp.config import get_data_config
from hpp.metrics import flow_warp
from hpp.metrics.synthetic import empty_batch, set_agent

TINY = get_data_config("tiny")


def _batch():
    b = empty_batch(TINY, batch_size=2)
    set_agent(b, 0, 0, 0.0, 0.0, 5.0, 0.0)  # ego
    set_agent(b, 0, 1, 10.0, 0.0, 1.0, 0.0, length=4.0, width=2.0)
    set_agent(b, 0, 2, 0.0, 10.0, 0.0, -2.0, heading=-np.pi / 2, length=1.0, width=1.0, agent_type=2)
    set_agent(b, 0, 3, -10.0, -10.0, 0.0, 0.0, agent_type=4)  # OTHER: not an occupancy type
    set_agent(b, 1, 0, 0.0, 0.0, 3.0, 4.0)
    return b


def test_predictions_and_plan():
    b = _batch()
    traj, scores = constant_velocity_predictions(b, num_steps=30, dt=0.1, num_modes=3)
    assert traj.shape == (2, TINY.num_agents, 3, 30, 2) and scores.shape == (2, TINY.num_agents, 3)
    assert traj[0, 1, 0, 9].tolist() == pytest.approx([11.0, 0.0])  # 1 s at 1 m/s
    assert traj[0, 2, 0, 29].tolist() == pytest.approx([0.0, 4.0])
    f = mode_speed_factors(3)
    assert f.tolist() == pytest.approx([1.0, 0.8, 1.2])
    assert traj[0, 1, 2, 9].tolist() == pytest.approx([10.0 + 1.2, 0.0])
    assert torch.all(traj[0, 5] == 0) and torch.all(scores[0, 5] == 0)  # padding slot
    assert scores[0, 1].sum() == pytest.approx(1.0) and scores[0, 1, 0] > scores[0, 1, 1]
    plan = constant_velocity_plan(b, plan_steps=30, dt=0.1)
    assert plan.shape == (2, 30, 2)
    assert plan[1, 9].tolist() == pytest.approx([3.0, 4.0])


def _reference_raster(cfg, x, y, heading, length, width):
    """Loop-based rasteriser (numpy) of one box, for the test only."""
    grid = np.zeros((cfg.grid_height, cfg.grid_width), bool)
    for ul in np.linspace(-0.5, 0.5, cfg.box_points_length):
        for uw in np.linspace(-0.5, 0.5, cfg.box_points_width):
            px = x + ul * length * np.cos(heading) - uw * width * np.sin(heading)
            py = y + ul * length * np.sin(heading) + uw * width * np.cos(heading)
            r = cfg.ego_row - int(np.round(px * cfg.pixels_per_meter))
            c = cfg.ego_col - int(np.round(py * cfg.pixels_per_meter))
            if 0 <= r < cfg.grid_height and 0 <= c < cfg.grid_width:
                grid[r, c] = True
    return grid


def test_occupancy_matches_loop_rasteriser_and_convention():
    b = _batch()
    occ = constant_velocity_occupancy(b, TINY)
    assert occ.shape == (2, TINY.num_occupancy_frames, TINY.grid_height, TINY.grid_width)
    expected = np.zeros_like(occ[0].numpy(), dtype=bool)
    for k, frame in enumerate(TINY.occupancy_frames):
        t = frame * TINY.dt
        expected[k] |= _reference_raster(TINY, 10.0 + t, 0.0, 0.0, 4.0, 2.0)
        expected[k] |= _reference_raster(TINY, 0.0, 10.0 - 2.0 * t, -np.pi / 2, 1.0, 1.0)
    assert np.array_equal(occ[0].numpy() > 0, expected)  # ego and OTHER excluded
    # grid convention: at 1 s agent 1 is at x = 11 -> rows 32 - round(11 -+ 2), cols 32 -+ 1
    rows, cols = np.nonzero(expected[0] & (np.arange(TINY.grid_width)[None] > 30))
    assert rows.min() == 32 - 13 and rows.max() == 32 - 9
    assert occ[1].sum() == 0  # sample 1 has only the ego
    with_ego = constant_velocity_occupancy(b, TINY.with_(occupancy_include_ego=True))
    assert with_ego[1].sum() > 0


def test_flow_values_and_warp_consistency():
    b = _batch()
    cfg = TINY
    occ = constant_velocity_occupancy(b, cfg)
    flow = constant_velocity_flow(b, cfg)
    assert flow.shape == (2, cfg.num_occupancy_frames, cfg.grid_height, cfg.grid_width, 2)
    # agent 1 (vx = 1 m/s, 1 s interval, 1 px/m): (d_col, d_row) = (0, 1)
    r, c = 32 - 11, 32
    assert flow[0, 0, r, c].tolist() == pytest.approx([0.0, 1.0])
    # agent 2 (vy = -2): d_col = vy * tau * ppm = -2
    assert flow[0, 0, 32, 32 - 8].tolist() == pytest.approx([-2.0, 0.0])
    assert torch.all(flow[0][occ[0] == 0] == 0)
    # warping frame k-1 by the backward flow of frame k gives frame k (integer displacements)
    for k in range(1, cfg.num_occupancy_frames):
        warped = flow_warp(occ[0, k - 1], flow[0, k])
        assert torch.all(warped[occ[0, k] > 0] > 0.99)

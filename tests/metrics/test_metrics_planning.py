"""Open-loop planning metrics (GameFormer / DIPP / OPGP) and closed-loop statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpp.config import get_data_config
from hpp.metrics import (
    ClosedLoopMetrics,
    CollisionRate,
    Dynamics,
    PlanL2At,
    circle_collision,
    closed_loop_statistics,
    dynamics,
    occupancy_collision,
    off_route,
    plan_l2_at,
    plan_miss,
    red_light_violation,
)
from hpp.metrics.planning import circle_centres, compare_to_gt, heading_from_plan


def _straight(t=50, speed=10.0, dt=0.1, y=0.0):
    x = speed * dt * np.arange(1, t + 1)
    return np.stack([x, np.full(t, y), np.zeros(t)], -1)


def test_circle_counts_by_length():
    xyh = torch.zeros(3, 1, 3, dtype=torch.float64)
    centres, mask = circle_centres(
        xyh, torch.tensor([3.0, 5.0, 10.0], dtype=torch.float64), torch.tensor([2.0, 2.0, 2.0], dtype=torch.float64)
    )
    assert mask.sum(-1).tolist() == [2, 3, 5]
    # 10 m bus: centres at 0, +-(l-w)/2 = +-4, +-(l-w)/4 = +-2
    xs = sorted(centres[2, 0, mask[2], 0].tolist())
    assert xs == pytest.approx([-4.0, -2.0, 0.0, 2.0, 4.0])


def test_circle_collision_threshold():
    ego = _straight()
    other = _straight()
    thr = (2.0 + 2.0) / math.sqrt(3.8)  # 2.052 m
    for gap, hit in ((thr - 0.01, True), (thr + 0.01, False)):
        o = other.copy()
        o[:, 1] = gap  # side by side
        assert circle_collision(ego, [4.5, 2.0], o[None], [[4.5, 2.0]]) is hit
    # invalid steps are ignored
    o = other.copy()
    valid = np.ones((1, 50), bool)
    valid[0] = False
    assert circle_collision(ego, [4.5, 2.0], o[None], [[4.5, 2.0]], valid) is False
    assert circle_collision(ego, [4.5, 2.0], np.zeros((0, 50, 3)), np.zeros((0, 2))) is False


def test_collision_rate_metric():
    ego = torch.tensor(np.stack([_straight(), _straight()]))
    other = torch.tensor(np.stack([_straight(y=1.0), _straight(y=10.0)]))[:, None]
    m = CollisionRate()
    m.update(
        ego,
        torch.tensor([[4.5, 2.0]] * 2),
        other,
        torch.tensor([[[4.5, 2.0]]] * 2),
        torch.ones(2, 1, 50, dtype=torch.bool),
    )
    assert float(m.compute()) == pytest.approx(0.5)


def test_plan_miss():
    gt = _straight()[:, :2]
    plan = gt.copy()
    assert not bool(plan_miss(plan, gt))
    plan[-1, 1] = 4.6  # 4.6 m from every GT point (the nearest GT point is the same x)
    assert bool(plan_miss(plan, gt))
    plan[-1, 1] = 4.4
    assert not bool(plan_miss(plan, gt))
    assert not bool(plan_miss(plan, gt, np.zeros(50, bool)))  # no valid GT -> not a miss


def test_plan_l2_at_steps_not_mean():
    gt = np.zeros((1, 50, 2))
    plan = np.zeros((1, 50, 2))
    plan[0, :, 0] = np.arange(50) * 0.1  # error grows linearly: 0.1 * step index
    res = plan_l2_at(plan, gt, dt=0.1)
    assert res[1.0] == pytest.approx(0.9)  # step 9, not the 5 s mean (2.45: GameFormer's bug)
    assert res[3.0] == pytest.approx(2.9)
    assert res[5.0] == pytest.approx(4.9)
    assert 5.0 not in plan_l2_at(plan[:, :30], gt[:, :30], dt=0.1)  # 3 s plan
    m = PlanL2At(dt=0.1)
    valid = np.ones((1, 50), bool)
    valid[0, 29] = False
    m.update(torch.tensor(plan), torch.tensor(gt), torch.tensor(valid))
    out = m.compute()
    assert float(out[0]) == pytest.approx(0.9) and math.isnan(float(out[1]))


def test_heading_from_plan():
    plan = torch.tensor([[1.0, 0.0], [2.0, 1.0], [1.0, 1.0]])
    h = heading_from_plan(plan)
    assert h[0] == pytest.approx(0.0)
    assert h[1] == pytest.approx(math.pi / 4)
    assert h[2] == pytest.approx(0.0)  # backwards step clipped to dx = 1e-3, dy = 0


def test_occupancy_collision_raster():
    cfg = get_data_config("womd_planning")
    grid = dict(
        grid_height=cfg.grid_height,
        grid_width=cfg.grid_width,
        pixels_per_meter=cfg.pixels_per_meter,
        ego_row=cfg.ego_row,
        ego_col=cfg.ego_col,
    )
    occ = torch.zeros(1, cfg.grid_height, cfg.grid_width, dtype=torch.bool)
    pose = torch.tensor([[10.0, 0.0, 0.0]])
    row = cfg.ego_row - 20  # x = 10 m
    occ[0, row, cfg.ego_col : cfg.ego_col + 3] = True  # 3 cells: not more than 3
    assert not bool(occupancy_collision(pose, torch.tensor([4.5, 2.0]), occ, grid))
    occ[0, row, cfg.ego_col - 1] = True  # 4 cells inside the enlarged box
    assert bool(occupancy_collision(pose, torch.tensor([4.5, 2.0]), occ, grid))


def test_route_checks():
    s = np.arange(60.0)
    route = np.stack([s, np.zeros(60), np.zeros(60), np.zeros(60), s], -1)[None]
    rv = np.ones((1, 60), bool)
    plan = _straight(t=30, speed=10.0)[None, :, :2]  # reaches x = 30
    assert not bool(off_route(plan, route, rv)[0])
    plan_off = plan.copy()
    plan_off[0, -1, 1] = 5.5
    assert bool(off_route(plan_off, route, rv)[0])
    assert bool(red_light_violation(plan, route, rv, [20.0], [True])[0])
    assert not bool(red_light_violation(plan, route, rv, [40.0], [True])[0])
    assert not bool(red_light_violation(plan, route, rv, [20.0], [False])[0])
    assert compare_to_gt(torch.tensor([True, True]), torch.tensor([True, False])).tolist() == [False, True]


def test_dynamics_hand():
    dt = 0.1
    t = np.arange(20) * dt
    x = 0.5 * 2.0 * t**2  # constant acceleration 2 m/s^2 along x
    traj = np.stack([x, np.zeros(20), np.zeros(20)], -1)
    d = dynamics(traj, dt)
    assert float(d["acc"]) == pytest.approx(2.0, abs=1e-6)
    assert float(d["jerk"]) == pytest.approx(0.0, abs=1e-6)
    assert float(d["lat_acc"]) == pytest.approx(0.0, abs=1e-9)
    m = Dynamics(dt)
    m.update(torch.tensor(traj)[None])
    assert float(m.compute()["acc"]) == pytest.approx(2.0, abs=1e-6)


def test_closed_loop_statistics():
    ex = _straight(t=40, speed=10.0)  # episode ended after 4 s
    log = _straight(t=80, speed=10.0)
    log[:, 1] = 1.0
    st = closed_loop_statistics(ex, log, collision=False, off_route=False)
    assert st["progress"] == pytest.approx(39.0)
    assert st["success"] == 1.0
    assert st["l2_3s"] == pytest.approx(1.0)
    # 5 s and 8 s: executed trajectory padded with its last point (x = 40)
    assert st["l2_5s"] == pytest.approx(math.hypot(50 - 40, 1.0))
    assert st["l2_8s"] == pytest.approx(math.hypot(80 - 40, 1.0))
    bad = closed_loop_statistics(ex, log[:40], collision=True, off_route=False)
    assert bad["success"] == 0.0 and "l2_5s" not in bad
    m = ClosedLoopMetrics()
    m.update([st, bad])
    out = m.compute()
    assert float(out["success"]) == pytest.approx(0.5)
    assert float(out["l2_5s"]) == pytest.approx(st["l2_5s"])

"""nuScenes planning (UniAD vs ST-P3/VAD), FIERY IoU/VPQ, ViP3D motion, CARLA driving score."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpp.config import get_data_config
from hpp.metrics import (
    VPQ,
    DrivingScore,
    NuScenesPlanningMetric,
    RouteRecord,
    ViP3DMotion,
    box_collision_steps,
    crop_slices,
    driving_score,
    infraction_score,
    nuscenes_planning,
    occupancy_iou,
    vpq,
)

CFG = get_data_config("nuscenes")
GRID = dict(
    grid_height=CFG.grid_height,
    grid_width=CFG.grid_width,
    pixels_per_meter=CFG.pixels_per_meter,
    ego_row=CFG.ego_row,
    ego_col=CFG.ego_col,
)


def test_uniad_vs_stp3_l2():
    gt = np.zeros((1, 6, 2))
    gt[0, :, 0] = np.arange(1, 7) * 2.0
    pred = gt.copy()
    pred[0, :, 1] = np.arange(1, 7) * 0.1  # per-step errors 0.1 .. 0.6
    occ = np.zeros((1, 6, 200, 200), bool)
    uniad = nuscenes_planning(pred, gt, np.ones((1, 6)), occ, GRID, "uniad")
    stp3 = nuscenes_planning(pred, gt, np.ones((1, 6)), occ, GRID, "stp3")
    assert uniad["l2"] == pytest.approx([0.2, 0.4, 0.6])  # at index 1/3/5
    assert stp3["l2"] == pytest.approx([0.15, 0.25, 0.35])  # mean up to the horizon
    # masked steps count 0 but stay in the denominator (UniAD)
    mask = np.ones((2, 6))
    mask[1] = 0
    both = nuscenes_planning(
        np.concatenate([pred, pred]), np.concatenate([gt, gt]), mask, np.zeros((2, 6, 200, 200), bool), GRID, "uniad"
    )
    assert both["l2"] == pytest.approx([0.1, 0.2, 0.3])


def test_box_collision_axis_aligned_with_offset_and_gt_mask():
    occ = torch.zeros(1, 6, 200, 200, dtype=torch.bool)
    traj = torch.zeros(1, 6, 2, dtype=torch.float64)
    traj[0, :, 0] = 10.0
    row, col = CFG.ego_row - 20, CFG.ego_col  # cell of x = 10
    # box spans x in [10 + 0.5 - 2.042, 10 + 0.5 + 2.042] = [8.458, 12.542]: 12.5 m inside, 8.0 m not
    occ[0, 0, row - 5, col] = True  # x = 12.5
    occ[0, 1, row + 4, col] = True  # x = 8.0 (outside the shifted box, inside a centred one)
    occ[0, 2, row, col + 3] = True  # y = -1.5: outside (W/2 = 0.925)
    box, centre = box_collision_steps(traj, occ, GRID)
    assert box[0, :3].tolist() == [True, False, False]
    assert not centre[0].any()
    # the box ignores ego yaw: a plan along y gives the same footprint orientation
    # GT masking: when the GT itself collides the step is not counted but stays in the total
    m = NuScenesPlanningMetric(GRID)
    m.update(traj, traj.clone(), torch.ones(1, 6), occ)
    assert m.compute()["uniad"]["obj_box_col"] == [0.0, 0.0, 0.0]
    gt = torch.zeros(1, 6, 2, dtype=torch.float64)
    gt[0, :, 0] = -10.0
    occ2 = occ.clone()
    occ2[0, 1] = occ[0, 0]
    occ2[0, 3] = occ[0, 0]
    m.reset()
    m.update(traj, gt, torch.ones(1, 6), occ2)
    out = m.compute()
    assert out["per_step"]["obj_box_col"] == [1.0, 1.0, 0.0, 1.0, 0.0, 0.0]
    assert out["uniad"]["obj_box_col"] == [1.0, 1.0, 0.0]
    assert out["stp3"]["obj_box_col"] == pytest.approx([1.0, 0.75, 0.5])


def test_crop_ranges():
    near = crop_slices(GRID, 30.0)
    far = crop_slices(GRID, 100.0)
    assert (near[0].start, near[0].stop) == (70, 130)
    assert (far[0].start, far[0].stop) == (0, 200)


def test_occupancy_iou():
    pred = np.zeros((2, 4, 4), bool)
    gt = np.zeros((2, 4, 4), bool)
    pred[0, :2] = True  # 8 cells
    gt[0, :1] = True  # 4 cells, all inside pred
    assert occupancy_iou(pred, gt) == pytest.approx(4 / 8)
    assert math.isnan(occupancy_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)))


def _frame(ids_boxes, h=10, w=10):
    f = np.zeros((h, w), np.int64)
    for i, (r0, r1, c0, c1) in ids_boxes:
        f[r0:r1, c0:c1] = i
    return f


def test_vpq_perfect_and_iou_threshold():
    g = _frame([(1, (0, 2, 0, 2)), (2, (5, 7, 5, 7))])
    assert vpq(g[None, None], g[None, None]) == pytest.approx(1.0)
    # IoU 1/4 for instance 1: no match -> TP 1 (iou 1), FN 1, FP 1 -> PQ = 1 / (1 + 0.5 + 0.5)
    p = _frame([(7, (0, 1, 0, 1)), (9, (5, 7, 5, 7))])
    m = VPQ()
    m.update(p[None, None], g[None, None])
    assert float(m.compute()["pq"]) == pytest.approx(0.5, abs=1e-6)
    # IoU exactly 0.5 (2 of 4 cells): FIERY's (inter + 1e-9) / (union + 1e-9) makes it a match
    p = _frame([(7, (0, 1, 0, 2)), (9, (5, 7, 5, 7))])
    m = VPQ()
    m.update(p[None, None], g[None, None])
    assert float(m.compute()["pq"]) == pytest.approx((1.0 + 0.5) / 2, abs=1e-6)


def test_vpq_id_switch_counts_fp_and_fn():
    g = _frame([(1, (0, 2, 0, 2))])
    p_a = _frame([(3, (0, 2, 0, 2))])
    p_b = _frame([(4, (0, 2, 0, 2))])
    pred = np.stack([p_a, p_b])[None]  # id switch at frame 1
    gt = np.stack([g, g])[None]
    m = VPQ()
    m.update(pred, gt)
    assert (float(m.tp), float(m.fp), float(m.fn)) == (1.0, 1.0, 1.0)
    assert float(m.compute()["pq"]) == pytest.approx(1.0 / 2.0, abs=1e-6)
    consistent = np.stack([p_a, p_a])[None]
    assert vpq(consistent, gt) == pytest.approx(1.0)


def test_vpq_fp_needs_area_in_crop():
    g = _frame([(1, (0, 2, 0, 2))])
    p = _frame([(1, (0, 2, 0, 2)), (2, (8, 10, 8, 10))])
    full = VPQ()
    full.update(p[None, None], g[None, None])
    crop = VPQ()
    crop.update(p[None, None, :5, :5], g[None, None, :5, :5])  # the extra instance is cropped away
    assert float(full.fp) == 1.0 and float(crop.fp) == 0.0


def test_vip3d_motion_hungarian_and_epa():
    t = 3
    gt_xy = np.zeros((2, t, 2))
    gt_xy[0, :, 0] = [1, 2, 3]
    gt_xy[1, :, 0] = [11, 12, 13]
    gt_centre = np.array([[0.0, 0.0], [10.0, 0.0]])
    gt_valid = np.ones((2, t), bool)
    pred = np.zeros((3, 2, t, 2))
    pred[0, 0] = gt_xy[0]  # perfect mode
    pred[0, 1] = gt_xy[0] + 5
    pred[1, :] = gt_xy[1] + np.array([0.0, 3.0])  # 3 m off: a miss
    pred_centre = np.array([[0.1, 0.0], [10.5, 0.0], [50.0, 50.0]])  # third is unmatched
    m = ViP3DMotion()
    m.update(
        torch.tensor(pred),
        torch.tensor(pred_centre),
        torch.tensor(gt_xy),
        torch.tensor(gt_valid),
        torch.tensor(gt_centre),
    )
    out = m.compute()
    assert float(out["minADE"]) == pytest.approx(1.5)
    assert float(out["minFDE"]) == pytest.approx(1.5)
    assert float(out["miss_rate"]) == pytest.approx(0.5)
    assert float(out["EPA"]) == pytest.approx((1 - 0.5 * 1) / 2)


def test_carla_versions():
    r = RouteRecord(route_completion=80.0, infractions={"collision_vehicle": 1, "red_light": 1})
    assert infraction_score(r, "1.0") == pytest.approx(0.6 * 0.7)
    assert infraction_score(r, "2.0") == pytest.approx(0.6 * 0.7)
    assert infraction_score(r, "2.1") == pytest.approx(1 / (1 + 0.7 + 0.4))
    slow = RouteRecord(100.0, {}, outside_lanes_pct=10.0, min_speed_pcts=[50.0])
    assert infraction_score(slow, "1.0") == pytest.approx(0.9)
    assert infraction_score(slow, "2.0") == pytest.approx(0.9 * (1 - 0.3 * 0.5))
    assert infraction_score(slow, "2.1") == pytest.approx(0.9 / (1 + 0.4 * 0.5))
    with pytest.raises(ValueError):
        infraction_score(RouteRecord(50.0, {"scenario_timeout": 1}), "1.0")
    clean = RouteRecord(50.0)
    res = driving_score([r, clean], "1.0")
    # mean of RC*IS, not mean(RC) * mean(IS)
    assert res["driving_score"] == pytest.approx((80 * 0.42 + 50) / 2)
    assert res["driving_score"] != pytest.approx(res["route_completion"] * res["infraction_score"])
    m = DrivingScore("2.1")
    m.update([r])
    m.update([clean])
    assert float(m.compute()["route_completion"]) == pytest.approx(65.0)

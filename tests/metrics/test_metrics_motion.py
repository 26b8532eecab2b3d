"""Motion metrics: marginal vs joint, masks, ties, WOMD miss-threshold scaling, mAP, overlap."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpp.metrics import (
    JointADE,
    MinADE,
    MinFDE,
    WaymoMotionMetrics,
    classify_trajectory,
    joint_ade,
    joint_fde,
    min_ade,
    min_fde,
    overlap_flags,
    top_mode_ade_fde,
    waymo_motion_metrics,
    waymo_speed_scale,
)
from hpp.metrics.motion import average_precision, boxes_overlap


def _two_agents():
    """Agent 0 is perfect in mode 0 (error 2 in mode 1); agent 1 perfect in mode 1 (error 2 in
    mode 0). Constant offsets, so ADE = FDE = offset."""
    t = 4
    gt = np.zeros((2, t, 2))
    gt[:, :, 0] = np.arange(1, t + 1)
    pred = np.repeat(gt[:, None], 2, axis=1).copy()
    pred[0, 1, :, 1] += 2.0
    pred[1, 0, :, 1] += 2.0
    return pred, gt, np.ones((2, t), bool)


def test_marginal_less_than_joint():
    pred, gt, valid = _two_agents()
    assert min_ade(pred, gt, valid) == pytest.approx(0.0)
    assert min_fde(pred, gt, valid) == pytest.approx(0.0)
    # shared mode: each mode has one agent off by 2 -> mean 1
    assert joint_ade(pred, gt, valid) == pytest.approx(1.0)
    assert joint_fde(pred, gt, valid) == pytest.approx(1.0)


def test_masks_and_all_invalid():
    pred, gt, valid = _two_agents()
    valid[1] = False  # agent 1 all invalid -> left out
    assert min_ade(pred, gt, valid) == pytest.approx(0.0)
    assert joint_ade(pred, gt, valid) == pytest.approx(0.0)
    assert math.isnan(min_ade(pred, gt, np.zeros_like(valid)))
    assert math.isnan(joint_fde(pred, gt, np.zeros_like(valid)))
    # invalid steps do not count: big error on an invalid step changes nothing
    pred2, gt2, valid2 = _two_agents()
    pred2[0, 0, 2] += 100.0
    valid2[0, 2] = False
    assert min_ade(pred2, gt2, valid2) == pytest.approx(0.0)


def test_fde_last_valid_vs_last():
    gt = np.zeros((1, 3, 2))
    pred = np.zeros((1, 1, 3, 2))
    pred[0, 0, 1, 0] = 3.0  # error 3 at step 1
    pred[0, 0, 2, 0] = 7.0  # error 7 at step 2 (invalid)
    valid = np.array([[True, True, False]])
    assert min_fde(pred, gt, valid) == pytest.approx(3.0)
    assert math.isnan(min_fde(pred, gt, valid, final_step="last"))


def test_ties_between_modes():
    gt = np.zeros((1, 2, 2))
    pred = np.ones((1, 3, 2, 2))  # three identical modes
    assert min_ade(pred, gt) == pytest.approx(math.sqrt(2))
    assert joint_ade(pred, gt) == pytest.approx(math.sqrt(2))


def test_top_mode_conventions():
    pred, gt, valid = _two_agents()
    scores = np.array([[0.9, 0.1], [0.9, 0.1]])  # agent 1's top mode is the wrong one
    ade, fde = top_mode_ade_fde(pred, scores, gt, valid)
    assert (ade, fde) == (pytest.approx(1.0), pytest.approx(1.0))
    valid[1, 2:] = False
    ade_gf, fde_gf = top_mode_ade_fde(pred, scores, gt, valid, convention="gameformer")
    # GameFormer divides by all 4 steps (2 invalid count 0) and FDE at invalid last step = 0
    assert ade_gf == pytest.approx((0 + 2 * 2 / 4) / 2)
    assert fde_gf == pytest.approx(0.0)


def test_metric_classes_match_functional():
    rng = np.random.default_rng(0)
    pred = rng.normal(size=(3, 4, 6, 5, 2))
    gt = rng.normal(size=(3, 4, 5, 2))
    valid = rng.random((3, 4, 5)) > 0.3
    m = MinADE()
    m.update(torch.tensor(pred[:2]), torch.tensor(gt[:2]), torch.tensor(valid[:2]))
    m.update(torch.tensor(pred[2:]), torch.tensor(gt[2:]), torch.tensor(valid[2:]))
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
    assert float(m.compute()) == pytest.approx(min_ade(flat(pred), flat(gt), flat(valid)))
    j = JointADE()
    j.update(torch.tensor(pred), torch.tensor(gt), torch.tensor(valid))
    per_scene = [joint_ade(pred[i], gt[i], valid[i]) for i in range(3)]
    assert float(j.compute()) == pytest.approx(np.nanmean(per_scene))
    f = MinFDE()
    f.update(torch.tensor(pred), torch.tensor(gt), torch.tensor(valid))
    assert float(f.compute()) == pytest.approx(min_fde(flat(pred), flat(gt), flat(valid)))


def test_speed_scale_bounds():
    s = waymo_speed_scale(torch.tensor([0.0, 1.4, 6.2, 11.0, 30.0]))
    assert s.tolist() == pytest.approx([0.5, 0.5, 0.75, 1.0, 1.0])


@pytest.mark.parametrize("speed,scale", [(1.4, 0.5), (11.0, 1.0)])
def test_miss_threshold_scaling(speed, scale):
    # heading 90 deg: longitudinal is +y. 3 s thresholds lat 1.0 / lon 2.0, scaled.
    t = 6
    gt = np.zeros((1, 1, t, 2))
    heading = np.full((1, 1, t), np.pi / 2)
    valid = np.ones((1, 1, t), bool)
    speed_arr = np.array([[speed]])
    lon_ok = 2.0 * scale - 1e-3
    lat_bad = 1.0 * scale + 1e-3
    pred = np.zeros((1, 2, 1, t, 2))
    pred[0, 0, 0, :, 1] = lon_ok  # along heading, just inside
    pred[0, 1, 0, :, 0] = -lat_bad  # lateral, just outside
    for mode, expected_miss in ((0, 0.0), (1, 1.0)):
        scores = np.array([[1.0, 0.5]]) if mode == 0 else np.array([[0.5, 1.0]])
        p = pred[:, [mode]]
        res = waymo_motion_metrics(
            p, scores[:, [mode]], gt, heading, valid, speed_arr, None, measure_steps=[t - 1], thresholds=[(1.0, 2.0)]
        )
        assert res["miss_rate"][0] == expected_miss


def test_joint_miss_needs_all_agents():
    t = 3
    gt = np.zeros((1, 2, t, 2))
    heading = np.zeros((1, 2, t))
    valid = np.ones((1, 2, t), bool)
    pred = np.zeros((1, 1, 2, t, 2))
    pred[0, 0, 1, :, 0] = 10.0  # second agent far off
    res = waymo_motion_metrics(
        pred,
        np.ones((1, 1)),
        gt,
        heading,
        valid,
        np.full((1, 2), 20.0),
        None,
        measure_steps=[t - 1],
        thresholds=[(1.0, 2.0)],
    )
    assert res["miss_rate"] == [1.0]
    assert res["minFDE"] == [pytest.approx(5.0)]


def test_map_first_match_true_positive_and_ties():
    # two objects; object A: modes (0.6 match, 0.4 match) -> TP then FP; object B: (0.7 miss)
    assert average_precision(torch.tensor([0.6, 0.4, 0.7]), torch.tensor([True, False, False]), 2) == pytest.approx(
        0.5 * 0.5
    )
    # tie: FP sorted before TP -> precision at the TP is 1/2
    assert average_precision(torch.tensor([0.5, 0.5]), torch.tensor([True, False]), 1) == pytest.approx(0.5)
    assert math.isnan(average_precision(torch.tensor([]), torch.tensor([], dtype=torch.bool), 0))


def test_map_dataset_accumulation_and_soft():
    t = 3
    gt = np.zeros((2, 1, t, 2))
    gt[:, 0, :, 0] = np.arange(1, t + 1)
    heading = np.zeros((2, 1, t))
    valid = np.ones((2, 1, t), bool)
    pred = np.repeat(gt[:, None], 2, axis=1).copy()  # both modes match for both objects
    scores = np.array([[0.8, 0.2], [0.6, 0.4]])
    types = torch.tensor([1, 1])
    m = WaymoMotionMetrics(measure_steps=[t - 1], thresholds=[(1.0, 2.0)])
    m.update(
        torch.tensor(pred[:1]),
        torch.tensor(scores[:1]),
        torch.tensor(gt[:1]),
        torch.tensor(heading[:1]),
        torch.tensor(valid[:1]),
        torch.full((1, 1), 5.0),
        types[:1],
    )
    m.update(
        torch.tensor(pred[1:]),
        torch.tensor(scores[1:]),
        torch.tensor(gt[1:]),
        torch.tensor(heading[1:]),
        torch.tensor(valid[1:]),
        torch.full((1, 1), 5.0),
        types[1:],
    )
    out = m.compute()
    # samples sorted 0.8 TP, 0.6 TP, 0.4 FP, 0.2 FP -> AP 1; soft mAP ignores the later matches
    assert float(out["mAP"].reshape(-1)[0]) == pytest.approx(1.0)
    assert float(out["soft_mAP"].reshape(-1)[0]) == pytest.approx(1.0)
    scores2 = np.array([[0.8, 0.2], [0.1, 0.9]])  # object 2's second (higher) mode is a miss
    pred2 = pred.copy()
    pred2[1, 1, 0, :, 1] += 10
    m.reset()
    m.update(
        torch.tensor(pred2),
        torch.tensor(scores2),
        torch.tensor(gt),
        torch.tensor(heading),
        torch.tensor(valid),
        torch.full((2, 1), 5.0),
        types,
    )
    out = m.compute()
    # normalised scores: 0.9 FP, 0.8 TP, 0.2 FP, 0.1 TP -> precisions 0, .5, .33, .5 -> monotone .5 .5 .5 .5
    assert float(out["mAP"].reshape(-1)[0]) == pytest.approx(0.5)


def test_classify_trajectory():
    z = torch.zeros(5, 2)
    start_h = torch.zeros(5)
    end = torch.tensor([[1.0, 0.0], [30.0, 0.5], [30.0, 5.0], [10.0, -10.0], [-5.0, 8.0]])
    end_h = torch.tensor([0.0, 0.0, 0.1, -1.5, 3.0])
    vel = torch.tensor([[0.5, 0.0], [10.0, 0.0], [10.0, 0.0], [8.0, 0.0], [8.0, 0.0]])
    types = classify_trajectory(z, start_h, vel, end, end_h, vel)
    # stationary, straight, straight-left, right turn, left U-turn
    assert types.tolist() == [0, 1, 2, 7, 4]


def test_boxes_overlap_and_overlap_rate():
    a = torch.tensor([0.0, 0.0, 0.0, 4.0, 2.0])
    assert bool(boxes_overlap(a, torch.tensor([3.9, 0.0, 0.0, 4.0, 2.0])))
    assert not bool(boxes_overlap(a, torch.tensor([4.0, 0.0, 0.0, 4.0, 2.0])))  # touching
    assert bool(boxes_overlap(a, torch.tensor([2.5, 2.5, math.pi / 4, 4.0, 2.0])))
    assert not bool(boxes_overlap(a, torch.tensor([3.5, 3.5, math.pi / 4, 4.0, 1.0])))
    xy = torch.stack([torch.arange(5.0), torch.zeros(5)], -1)[None]  # moving along x
    size = torch.tensor([4.0, 2.0]).expand(1, 5, 2)
    other = torch.zeros(1, 1, 5, 5)
    other[..., 0], other[..., 3], other[..., 4] = 10.0, 4.0, 2.0  # parked at x = 10
    valid = torch.ones(1, 1, 5, dtype=torch.bool)
    assert not bool(overlap_flags(xy, size, other, valid, step=4))
    other[..., 0] = 7.5
    assert bool(overlap_flags(xy, size, other, valid, step=4))  # at step 4 (x=4) gap 3.5 < 4
    assert not bool(overlap_flags(xy, size, other, valid, step=3))


def test_official_waymo_motion_metrics(reference_env, tmp_path):
    """The spec's toy scene (two agents, noisy modes) through Waymo's op: ours agrees on every
    breakdown (more cases in test_metrics_waymo_reference.py)."""
    from hpp.metrics.reference import motion_case, official_motion_table, run_reference
    from hpp.metrics.womd import WaymoMotionConfig, WaymoMotionInputs, womd_motion_metrics

    config = WaymoMotionConfig(
        prediction_steps_per_second=10, track_future_samples=30, step_configurations=((14, 1.0, 2.0), (29, 1.0, 2.0))
    )
    rng = np.random.default_rng(11)
    tg = config.num_track_steps
    gt = np.zeros((1, 2, tg, 7), np.float32)
    gt[0, :, :, 0] = np.arange(tg) * np.array([[0.8], [1.2]])  # 8 and 12 m/s along x
    gt[0, 1, :, 1] = 6.0
    gt[0, :, :, 2:4] = [4.5, 2.0]
    gt[0, :, :, 5] = [[8.0], [12.0]]
    valid = np.ones((1, 2, tg), bool)
    valid[0, 1, -3:] = False  # agent 1 not measurable at 3 s
    fut = gt[0][:, config.prediction_track_steps(), :2]  # (2, 30, 2)
    pred = fut[None, :, None, None] + rng.normal(0, 1.2, (1, 2, 3, 1, 30, 2)).cumsum(-2) * 0.1
    inputs = WaymoMotionInputs.from_numpy(
        dict(
            prediction_trajectory=pred.astype(np.float32),
            prediction_score=np.array([[[0.5, 0.3, 0.2]] * 2], np.float32),
            ground_truth_trajectory=gt,
            ground_truth_is_valid=valid,
            prediction_ground_truth_indices=np.array([[[0], [1]]]),
            prediction_ground_truth_indices_mask=np.ones((1, 2, 1), bool),
            object_type=np.array([[1, 3]]),
        )
    )
    official = official_motion_table(
        run_reference([motion_case("toy", inputs, config, tmp_path)], tmp_path)["toy"], config
    )
    ours = womd_motion_metrics(inputs, config)
    assert set(ours) == set(official)
    for key, value in official.items():
        if math.isnan(ours[key]):  # nothing measured: the op prints -1 (no such type) or 0
            assert math.isnan(value) or value == 0.0, key
        else:
            assert ours[key] == pytest.approx(value, rel=1e-6, abs=1e-7), key
    # the cyclist's only target is invalid at 3 s: left out (the op's empty mean prints 0)
    assert math.isnan(ours[("CYCLIST", 3.0, "minFDE")]) and official[("CYCLIST", 3.0, "minFDE")] == 0.0
    assert ours[("CYCLIST", 1.5, "minFDE")] > 0


def test_states_merge_like_ddp():
    """Two ranks' states merged (what DDP sync does with sum/cat) equal one pass over all data."""
    rng = np.random.default_rng(4)
    n, m, t = 6, 3, 6
    pred = torch.tensor(rng.normal(size=(n, m, 1, t, 2)))
    scores = torch.tensor(rng.random((n, m)))
    gt = torch.tensor(rng.normal(size=(n, 1, t, 2)) * 0.5)
    heading = torch.zeros(n, 1, t, dtype=torch.float64)
    valid = torch.ones(n, 1, t, dtype=torch.bool)
    speed = torch.full((n, 1), 5.0, dtype=torch.float64)
    types = torch.tensor([0, 1, 1, 2, 0, 1])
    args = lambda s: (pred[s], scores[s], gt[s], heading[s], valid[s], speed[s], types[s])  # noqa: E731
    full = WaymoMotionMetrics([2, 5], [(1.0, 2.0), (1.8, 3.6)])
    full.update(*args(slice(0, n)))
    a = WaymoMotionMetrics([2, 5], [(1.0, 2.0), (1.8, 3.6)])
    b = WaymoMotionMetrics([2, 5], [(1.0, 2.0), (1.8, 3.6)])
    a.update(*args(slice(0, 3)))
    b.update(*args(slice(3, n)))
    a.merge_state(b)
    ref, got = full.compute(), a.compute()
    for key in ref:
        assert torch.allclose(ref[key], got[key], equal_nan=True), key

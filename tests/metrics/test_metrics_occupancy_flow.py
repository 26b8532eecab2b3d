"""Waymo occupancy-flow metrics: Keras PR-AUC, soft IoU, EPE, warp, waypoint skipping."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates

from hpp.metrics import (
    OccupancyAUC,
    OccupancyFlowMetrics,
    flow_epe,
    flow_warp,
    occupancy_auc,
    occupancy_flow_metrics,
    soft_iou,
)
from hpp.metrics.occupancy_flow import CASE_ARRAYS


def keras_pr_auc_reference(pred: np.ndarray, true: np.ndarray, num_thresholds: int = 100) -> float:
    """Independent numpy port: explicit thresholds (``pred > thr``) and the Keras
    ``interpolate_pr_auc`` closed form, written from the formula (no bucketing)."""
    eps = 1e-7
    thr = np.array(
        [-eps] + [i / (num_thresholds - 1) for i in range(1, num_thresholds - 1)] + [1 + eps], dtype=np.float32
    )
    p = np.clip(pred.astype(np.float32).ravel(), 0, 1)
    y = true.ravel() != 0
    above = p[None, :] > thr[:, None]
    tp = (above & y).sum(1).astype(np.float64)
    fp = (above & ~y).sum(1).astype(np.float64)
    fn = y.sum() - tp
    auc = 0.0
    for i in range(num_thresholds - 1):
        dtp = tp[i] - tp[i + 1]
        pp, pn = tp[i] + fp[i], tp[i + 1] + fp[i + 1]
        dp = pp - pn
        slope = dtp / dp if dp > 0 else 0.0
        intercept = tp[i + 1] - slope * pn
        ratio = pp / pn if (pp > 0 and pn > 0) else 1.0
        den = tp[i + 1] + fn[i + 1]
        auc += slope * (dtp + intercept * np.log(ratio)) / den if den > 0 else 0.0
    return auc


def _cases():
    rng = np.random.default_rng(0)
    yield rng.random((4, 16, 16)), rng.random((4, 16, 16)) > 0.8
    true = rng.random((32, 32)) > 0.9
    yield np.clip(true * 0.7 + rng.normal(0, 0.2, true.shape), 0, 1), true
    yield np.full((8, 8), 0.5), rng.random((8, 8)) > 0.5  # ties: constant prediction
    yield np.round(rng.random((20, 20)) * 255) / 255, rng.random((20, 20)) > 0.7  # uint8 levels
    yield true.astype(float), true  # perfect
    yield rng.random((10, 10)), np.zeros((10, 10), bool)  # empty GT


@pytest.mark.parametrize("case", list(range(6)))
def test_auc_matches_independent_keras_formula(case):
    pred, true = list(_cases())[case]
    assert occupancy_auc(pred, true) == pytest.approx(keras_pr_auc_reference(pred, true), abs=1e-6)


def test_auc_hand_values():
    assert occupancy_auc(np.zeros((4, 4)), np.zeros((4, 4))) == 0.0  # empty GT -> 0
    true = np.zeros((4, 4), bool)
    true[0, 0] = True
    assert occupancy_auc(true.astype(float), true) == pytest.approx(1.0, abs=1e-9)
    # torch input, same number
    assert occupancy_auc(torch.tensor(true, dtype=torch.float32), torch.tensor(true)) == pytest.approx(1.0)


def test_auc_is_not_sklearn_average_precision():
    from sklearn.metrics import average_precision_score, roc_auc_score

    rng = np.random.default_rng(3)
    true = rng.random(200) > 0.8
    pred = np.clip(true * 0.2 + rng.random(200) * 0.8, 0, 1)
    ours = occupancy_auc(pred, true)
    # 0.4875 (Keras interpolated PR-AUC) vs 0.4936 (sklearn step-wise AP)
    assert abs(ours - average_precision_score(true, pred)) > 5e-3
    assert abs(ours - roc_auc_score(true, pred)) > 1e-2
    assert ours == pytest.approx(keras_pr_auc_reference(pred, true), abs=1e-6)


def test_streaming_auc_equals_pooled():
    rng = np.random.default_rng(1)
    pred, true = rng.random((6, 8, 8)), rng.random((6, 8, 8)) > 0.6
    m = OccupancyAUC()
    for i in range(6):
        m.update(torch.tensor(pred[i]), torch.tensor(true[i]))
    assert float(m.compute()) == pytest.approx(occupancy_auc(pred, true), abs=1e-12)


def test_soft_iou_hand():
    p = np.array([[0.5, 1.0], [0.0, 0.0]])
    g = np.array([[1, 0], [0, 0]])
    # I = 0.5, sum p = 1.5, sum g = 1 -> 0.5 / 2.0
    assert soft_iou(p, g) == pytest.approx(0.25)
    assert soft_iou(np.zeros((2, 2)), np.zeros((2, 2))) == 0.0


def test_flow_epe_excludes_zero_true_flow():
    true = np.zeros((2, 2, 2))
    true[0, 0] = [3.0, 4.0]
    pred = np.ones((2, 2, 2)) * 10  # errors at zero-flow cells must not count
    pred[0, 0] = [0.0, 0.0]
    assert flow_epe(pred, true) == pytest.approx(5.0)
    assert flow_epe(pred, np.zeros((2, 2, 2))) == 0.0


@pytest.mark.parametrize("scale", [0.3, 3.0, 40.0])
def test_warp_matches_scipy_grid_constant(scale):
    rng = np.random.default_rng(int(scale * 10))
    origin = (rng.random((24, 20)) > 0.6).astype(float)
    flow = rng.normal(0, scale, (24, 20, 2))
    rows, cols = np.meshgrid(np.arange(24), np.arange(20), indexing="ij")
    ref = map_coordinates(origin, [rows + flow[..., 1], cols + flow[..., 0]], order=1, mode="grid-constant", cval=0.0)
    assert np.abs(flow_warp(origin, flow).numpy() - ref).max() < 1e-9


def test_warp_half_cell_outside_blends_with_zero():
    origin = np.ones((3, 3))
    flow = np.zeros((3, 3, 2))
    flow[..., 0] = -0.5  # sample half a cell to the left
    out = flow_warp(origin, flow).numpy()
    assert out[:, 0] == pytest.approx([0.5, 0.5, 0.5])
    assert out[:, 1] == pytest.approx([1.0, 1.0, 1.0])


def _scenario(k=3, h=8, w=8):
    true_obs = np.zeros((k, h, w), bool)
    true_occ = np.zeros((k, h, w), bool)
    true_obs[0, 2:4, 2:4] = True
    true_obs[2, 5:7, 5:7] = True  # waypoint 1 empty
    true_occ[1, 0, 0] = True
    flow = np.zeros((k, h, w, 2))
    origin = np.zeros((k, h, w), bool)
    origin[0] = true_obs[0]
    return true_obs, true_occ, flow, origin


def test_waypoint_skipping_and_mean():
    true_obs, true_occ, flow, origin = _scenario()
    pred = true_obs.astype(float)
    res = occupancy_flow_metrics(
        pred, true_obs, true_occ, flow, origin, pred_occluded=true_occ.astype(float), pred_flow=flow
    )
    # observed GT present at waypoints 0 and 2 only; a perfect prediction scores 1 on both
    assert res["num_waypoints_auc_observed"] == 2
    assert res["auc_observed"] == pytest.approx(1.0)
    assert res["soft_iou_observed"] == pytest.approx(1.0)
    assert res["num_waypoints_auc_occluded"] == 1
    # has_flow: k0 (obs & prev=True), k1 (occ & prev occ=True? no: occ[0] empty; obs[1] empty) -> False,
    # k2 (obs[2] & obs[1]=False; occ[2]=False) -> False
    assert res["num_waypoints_epe"] == 1
    # an all-zero prediction scores the prevalence (4/64) on waypoints 0 and 2; including the
    # empty waypoint 1 (AUC 0) would give 2/3 of that
    res_bad = occupancy_flow_metrics(np.zeros_like(pred), true_obs, true_occ, flow, origin)
    assert res_bad["auc_observed"] == pytest.approx(4 / 64)


def test_flow_grounded_argument_order():
    # Prediction occupies a cell that GT does not: with (true, pred) order the AUC is penalised.
    k, h, w = 1, 6, 6
    true_obs = np.zeros((k, h, w), bool)
    true_obs[0, 1, 1] = True
    origin = np.ones((k, h, w), bool)
    flow = np.zeros((k, h, w, 2))
    pred = np.zeros((k, h, w))
    pred[0, 1, 1] = 1.0
    pred[0, 4, 4] = 1.0
    res = occupancy_flow_metrics(pred, true_obs, np.zeros_like(true_obs), flow, origin, pred_flow=flow)
    assert res["flow_grounded_auc"] == pytest.approx(occupancy_auc(pred, true_obs))
    swapped = occupancy_auc(true_obs.astype(float), pred)
    assert res["flow_grounded_auc"] != pytest.approx(swapped)
    assert res["flow_grounded_soft_iou"] == pytest.approx(0.5)


def test_metric_class_per_scenario_mean():
    true_obs, true_occ, flow, origin = _scenario()
    rng = np.random.default_rng(5)
    preds = [true_obs.astype(float), rng.random(true_obs.shape)]
    m = OccupancyFlowMetrics()
    t = lambda x: torch.tensor(np.stack([x, x]))  # noqa: E731
    m.update(t(true_obs), t(true_occ), t(flow), t(origin), torch.tensor(np.stack(preds)))
    per = [occupancy_flow_metrics(p, true_obs, true_occ, flow, origin)["auc_observed"] for p in preds]
    out = m.compute()
    assert float(out["auc_observed"]) == pytest.approx(np.mean(per))
    assert "epe" not in out and "auc_occluded" not in out
    # empty scenario: counted as 0 by default, skipped on request
    empty = np.zeros_like(true_obs)
    for count_empty, expected in ((True, 0.5), (False, 1.0)):
        m = OccupancyFlowMetrics(count_empty_scenarios=count_empty)
        m.update(
            torch.tensor(np.stack([true_obs, empty])),
            t(true_occ),
            t(flow),
            t(origin),
            torch.tensor(np.stack([true_obs, empty]).astype(float)),
        )
        assert float(m.compute()["auc_observed"]) == pytest.approx(expected)


def test_official_waymo_occupancy_metrics(reference_env, tmp_path):
    """Waymo's ``compute_occupancy_flow_metrics`` (Keras AUC, soft IoU, EPE, waypoint skipping;
    flow warp restated, see hpp/metrics/reference/waymo_official.py) on two random scenarios:
    ours per scenario, averaged, agrees to 1e-6 (more in test_metrics_waymo_reference.py)."""
    from hpp.metrics.reference import OCC_FIELD_KEYS, occupancy_case, run_reference

    rng = np.random.default_rng(7)
    shape = (2, 3, 16, 16)
    true_obs, true_occ = rng.random(shape) > 0.8, rng.random(shape) > 0.95
    true_obs[1, 1] = False  # one empty waypoint
    flow = rng.normal(0, 2, shape + (2,)) * true_obs[..., None]
    origin = rng.random(shape) > 0.7
    arrays = dict(
        true_observed=true_obs,
        true_occluded=true_occ,
        true_flow=flow,
        flow_origin=origin,
        pred_observed=rng.random(shape),
        pred_occluded=rng.random(shape) * 0.3,
        pred_flow=flow + rng.normal(0, 0.5, flow.shape),
    )
    official = run_reference([occupancy_case("occ", tmp_path, **arrays)], tmp_path)["occ"]["values"]
    m = OccupancyFlowMetrics()
    m.update(*(torch.tensor(arrays[k], dtype=torch.float32) for k in CASE_ARRAYS))
    ours = m.compute()
    for field, key in OCC_FIELD_KEYS.items():
        assert float(ours[key]) == pytest.approx(np.mean(official[field]), rel=1e-6, abs=1e-7), key
    assert official["num_waypoints_with_observed_occupancy"] == [3, 2]


def test_per_waypoint_values_average_to_the_scenario_mean():
    from hpp.metrics.occupancy_flow import occupancy_flow_metrics_batched

    true_obs, true_occ, flow, origin = _scenario()
    rng = np.random.default_rng(3)
    pred = torch.tensor(rng.random(true_obs.shape))[None]
    t = lambda x: torch.tensor(x)[None]  # noqa: E731
    args = (t(true_obs), t(true_occ), t(flow), t(origin), pred, pred, t(flow) + 0.5)
    mean = occupancy_flow_metrics_batched(*args)
    per = occupancy_flow_metrics_batched(*args, per_waypoint=True)
    assert set(per) == set(mean)
    for key, (values, has) in per.items():
        assert values.shape == has.shape == (1, true_obs.shape[0]) and has.dtype == torch.bool
        assert int(has.sum()) == int(mean[key][1][0])
        assert float(values[has].mean()) == pytest.approx(float(mean[key][0][0])), key

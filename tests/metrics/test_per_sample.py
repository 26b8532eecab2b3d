"""Per-sample outcomes (hpp.metrics.per_sample): they average to EvalSuite's numbers, NaN
where nothing is measurable, and paired differences are exact."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpp.baselines import constant_velocity_predictions
from hpp.config import get_data_config
from hpp.metrics.per_sample import (
    OCCUPANCY_FLOW_OUTCOMES,
    motion_outcomes,
    occupancy_outcomes,
    paired_difference,
    planning_outcomes,
)
from hpp.metrics.suite import EvalSuite
from hpp.metrics.synthetic import empty_batch, set_agent

CFG = get_data_config("womd_planning")


def _batch():
    b = empty_batch(CFG, batch_size=2)
    for i in range(2):
        set_agent(b, i, 0, 0.0, 0.0, 10.0, 0.0, dt=CFG.dt)  # ego
        set_agent(b, i, 1, 20.0, 0.0, 10.0, 0.0, dt=CFG.dt)  # ahead, same speed
        set_agent(b, i, 2, 0.0, 30.0, 0.0, 0.0, dt=CFG.dt)  # parked
    return b


def _plans():
    """Sample 0 catches the car 20 m ahead (closing at 20 m/s: contact after ~0.8 s); sample 1
    drives 1 m/s slower than the logged ego (no collision, L2 grows 1 m per second)."""
    t = torch.arange(1, CFG.plan_steps + 1, dtype=torch.float32) * CFG.dt
    plan = torch.zeros(2, CFG.plan_steps, 2)
    plan[0, :, 0] = 30.0 * t
    plan[1, :, 0] = 9.0 * t
    return plan


def test_planning_outcomes_average_to_the_suite_and_grow_with_the_horizon():
    b, plan = _batch(), _plans()
    suite = EvalSuite(CFG)
    suite.update(b, None, None, plan)
    res = suite.compute()["planning"]
    out = planning_outcomes(b, plan, CFG.dt, l2_seconds=(1, 3, 5), collision_seconds=(0.5, 1, 2, 3), ade=True)
    assert out["collision"].tolist() == [1.0, 0.0]
    assert out["collision"].mean() == pytest.approx(res["collision_rate"])
    for key in ("l2_1s", "l2_3s", "l2_5s"):
        assert out[key].mean() == pytest.approx(res[key], rel=1e-6)
    assert out["l2_3s"][1] == pytest.approx(3.0, abs=1e-4)
    # Within 0.5 s the fast plan has not reached the car yet; within 1 s it has.
    assert out["collision_0.5s"].tolist() == [0.0, 0.0]
    assert out["collision_1s"].tolist() == [1.0, 0.0]
    assert out["collision_3s"].tolist() == out["collision"].tolist()
    # Plan ADE: the mean L2 over the plan (slow sample: 1 m/s times the mean time).
    assert out["plan_ade"][1] == pytest.approx(CFG.dt * (CFG.plan_steps + 1) / 2, rel=1e-5)


def test_planning_outcomes_leave_out_horizons_beyond_the_plan_and_invalid_steps():
    b, plan = _batch(), _plans()[:, :20]  # a 2 s plan
    b.agent_future_valid[1, 0, 9] = False  # sample 1's log has a hole at 1 s
    out = planning_outcomes(b, plan, CFG.dt, l2_seconds=(1, 3), collision_seconds=(1, 3))
    assert "l2_3s" not in out and "collision_3s" not in out  # absent, not NaN
    assert math.isnan(out["l2_1s"][1]) and not math.isnan(out["l2_1s"][0])


def test_motion_outcomes_are_each_samples_mean_over_its_targets():
    b = _batch()
    pred, _ = constant_velocity_predictions(b, CFG.future_steps, CFG.dt, num_modes=2)
    out = motion_outcomes(b, pred)
    assert out["min_ade"] == pytest.approx([0.0, 0.0], abs=1e-6)
    shifted = pred.clone()
    shifted[0, :, 0, :, 0] += 1.0  # sample 0: best mode 1 m off...
    shifted[0, :, 1, :, 0] += 3.0  # ... the other 3 m
    out = motion_outcomes(b, shifted)
    assert out["min_ade"] == pytest.approx([1.0, 0.0], abs=1e-5)
    assert out["min_fde"] == pytest.approx([1.0, 0.0], abs=1e-5)
    suite = EvalSuite(CFG)
    suite.update(b, shifted, None, None)
    # Both samples have two targets, so the sample mean equals the suite's agent mean.
    assert out["min_ade"].mean() == pytest.approx(suite.compute()["motion"]["minADE_all_steps"], rel=1e-6)
    b.agent_valid[1, 1:] = False  # sample 1: no target left
    assert math.isnan(motion_outcomes(b, shifted)["min_ade"][1])


def test_occupancy_outcomes_nan_without_ground_truth():
    b = _batch()
    b.occ_observed[0, :, 10:14, 10:14] = True
    out = occupancy_outcomes(b, b.occ_observed.float())
    assert out["occ_auc"][0] == pytest.approx(1.0) and out["occ_iou"][0] == pytest.approx(1.0)
    assert math.isnan(out["occ_auc"][1]) and math.isnan(out["occ_iou"][1])


def test_occupancy_outcomes_cover_table5_when_the_prediction_has_occluded_and_flow():
    b = _batch()
    # A car moving 2 rows up per frame: it came from 2 rows below (backward flow d_row = +2).
    b.occ_observed[0, :, 10:14, 10:14] = True
    b.flow_origin_occupancy[0, :, 12:16, 10:14] = True
    b.flow[0, :, 10:14, 10:14, 1] = 2.0
    observed = b.occ_observed.float()
    assert set(occupancy_outcomes(b, observed)) == {"occ_auc", "occ_iou"}
    out = occupancy_outcomes(b, observed, torch.zeros_like(observed), b.flow.clone())
    assert set(out) == set(OCCUPANCY_FLOW_OUTCOMES)
    assert out["flow_epe"][0] == pytest.approx(0.0) and out["flow_traced_auc"][0] == pytest.approx(1.0)
    assert math.isnan(out["occ_auc_occluded"][0])  # no occluded ground truth to score
    # A flow that points one cell off moves the traced occupancy off the car: EPE 1 cell.
    shifted = b.flow.clone()
    shifted[..., 0] += 1.0
    off = occupancy_outcomes(b, observed, None, shifted)
    assert off["flow_epe"][0] == pytest.approx(1.0)
    assert off["flow_traced_iou"][0] < out["flow_traced_iou"][0]


def test_paired_difference_is_exact_and_checks_the_samples():
    values = np.array([0.0, 1.0, 1.0, 0.0, math.nan])
    ids = ["a", "a", "b", "c", "c"]
    same = paired_difference(values, values, ids)
    assert (same["mean"], same["low"], same["high"]) == (0.0, 0.0, 0.0)
    assert same["num_samples"] == 4  # NaN left out
    shifted = paired_difference(values + 2.0, values, ids)
    assert shifted["mean"] == pytest.approx(2.0) and shifted["low"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="not the same samples"):
        paired_difference(values, values[:3], ids)

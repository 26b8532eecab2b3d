"""Ours vs Waymo's official code (waymo-open-dataset 1.6.7 on TensorFlow 2.13.1), run in the
reference environment ``.venv-ref`` as a subprocess on saved arrays (``hpp.metrics.reference``).

Every case goes to one reference process (module fixture, ~10 s of TensorFlow start-up and ops).
Outside CI a missing reference environment skips these tests; in CI (CI=true) it fails them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpp.metrics import OccupancyFlowMetrics
from hpp.metrics.occupancy_flow import CASE_ARRAYS
from hpp.metrics.reference import (
    OCC_FIELD_KEYS,
    ReferenceUnavailable,
    motion_case,
    occupancy_case,
    official_motion_table,
    run_reference,
)
from hpp.metrics.womd import (
    BREAKDOWN_TYPES,
    WaymoMotionConfig,
    WaymoMotionInputs,
    flat_key,
    womd_inputs_from_batch,
    womd_motion_metrics,
)

CHALLENGE = WaymoMotionConfig()  # 2 Hz predictions, 8 s, steps 5 / 9 / 15
CHALLENGE_10HZ = WaymoMotionConfig(
    prediction_steps_per_second=10, step_configurations=((29, 1.0, 2.0), (49, 1.8, 3.6), (79, 3.0, 6.0))
)
SIZES = {1: (4.6, 2.0), 2: (0.9, 0.9), 3: (1.9, 0.8), 4: (2.0, 1.5)}
REL, ABS = 1e-6, 1e-7


def synthetic_tracks(rng: np.random.Generator, b: int, a: int, config: WaymoMotionConfig):
    """``(B, A, TG, 7)`` 10 Hz tracks of 9.1 s: agents within ~15 m of each other (so boxes
    overlap), speeds 0-16 m/s (both speed-scale bounds), yaw rates up to a U-turn, a few agents
    that appear after the current step or end early, and random dropped steps."""
    tg, h, dt = config.num_track_steps, config.track_history_samples, 1.0 / config.track_steps_per_second
    t = (np.arange(tg) - h) * dt
    speed = rng.choice([0.0, 0.8, 3.0, 7.0, 12.0, 16.0], size=(b, a)) + rng.uniform(0, 0.5, (b, a))
    accel = rng.uniform(-1.0, 1.0, (b, a))
    yaw_rate = rng.choice([0.0, 0.0, 0.05, -0.08, 0.25, -0.3, 0.45], size=(b, a))
    heading0 = rng.uniform(-math.pi, math.pi, (b, a))
    v = np.clip(speed[..., None] + accel[..., None] * t, 0, None)
    heading = heading0[..., None] + yaw_rate[..., None] * t
    x0 = rng.uniform(-15, 15, (b, a, 2))
    step_xy = np.stack([np.cos(heading), np.sin(heading)], -1) * (v * dt)[..., None]
    xy = x0[:, :, None] + np.cumsum(step_xy, 2) - np.cumsum(step_xy, 2)[:, :, h : h + 1]
    obj_type = rng.choice([1, 1, 1, 2, 2, 3, 3, 4], size=(b, a))
    size = np.array([SIZES[int(o)] for o in obj_type.ravel()]).reshape(b, a, 2)
    track = np.concatenate(
        [
            xy,
            np.broadcast_to(size[:, :, None], (b, a, tg, 2)),
            heading[..., None],
            (np.stack([np.cos(heading), np.sin(heading)], -1) * v[..., None]),
        ],
        -1,
    )
    valid = rng.random((b, a, tg)) > 0.08
    valid[:, :, h] = True
    ends = rng.random((b, a)) < 0.25  # tracks ending between 2 s and 7 s
    cut = h + rng.integers(20, 70, (b, a))
    valid &= ~(ends[..., None] & (np.arange(tg) >= cut[..., None]))
    late = rng.random((b, a)) < 0.1  # not valid now, valid later (never an overlap object)
    late[:, :3] = False
    valid[late, : h + 5] = False
    return track.astype(np.float32), valid, obj_type


def synthetic_predictions(rng, track, valid, indices, config: WaymoMotionConfig, k: int = 6):
    """Modes around the ground truth of the indexed agents: a drift growing with time, one mode
    shifted 2.5 m in y, one with triple the error; distinct unnormalised confidences."""
    b, m, n = indices.shape
    rows = np.arange(b)[:, None, None]
    fut = track[rows, indices][..., config.prediction_track_steps(), :2]  # (B, M, N, TP, 2)
    tp = fut.shape[-2]
    t = (np.arange(1, tp + 1) / tp)[:, None]  # 0 .. 1 over the 8 s
    # Some predictions good, some hopeless: the scale is per prediction, jittered per mode.
    scale = rng.choice([0.3, 2.0, 5.0, 12.0], (b, m, 1, 1, 1, 1)) * rng.uniform(0.5, 1.5, (b, m, k, 1, 1, 1))
    drift = rng.normal(0, 1, (b, m, k, n, 1, 2)) * scale
    pred = fut[:, :, None] + drift * t + rng.normal(0, 0.15, (b, m, k, n, tp, 2))
    pred[:, :, 1] += np.array([0.0, 2.5])
    pred[:, :, 2] = fut + (pred[:, :, 2] - fut) * 3.0
    score = rng.permutation(np.arange(1, b * m * k + 1)).reshape(b, m, k) * 0.37 + rng.random((b, m, k))
    return pred.astype(np.float32), score.astype(np.float32)


def synthetic_inputs(seed: int, config: WaymoMotionConfig, joint: bool) -> WaymoMotionInputs:
    rng = np.random.default_rng(seed)
    b, a = 24, 7
    track, valid, obj_type = synthetic_tracks(rng, b, a, config)
    if joint:
        indices = np.stack([rng.choice(3, 2, replace=False) for _ in range(b)])[:, None]  # (B, 1, 2)
    else:
        indices = np.stack([rng.permutation(a)[:3] for _ in range(b)])[:, :, None]  # (B, 3, 1)
        indices[:, 0, 0] = 0  # always one of the agents valid now
    pred, score = synthetic_predictions(rng, track, valid, indices, config)
    return WaymoMotionInputs.from_numpy(
        dict(
            prediction_trajectory=pred,
            prediction_score=score,
            ground_truth_trajectory=track,
            ground_truth_is_valid=valid,
            prediction_ground_truth_indices=indices.astype(np.int64),
            prediction_ground_truth_indices_mask=np.ones(indices.shape, bool),
            object_type=obj_type,
        )
    )


def _real_batches(shared_data, n_samples=48):
    from torch.utils.data import DataLoader, Subset

    from hpp.data.batch import collate
    from hpp.data.dataset import ScenarioDataset
    from hpp.inference import constant_velocity, load_checkpoint, predict
    from hpp.paths import TINY_CHECKPOINT

    model, preset = load_checkpoint(TINY_CHECKPOINT)
    dataset = ScenarioDataset(shared_data / "womd", preset.data, split="val")
    loader = DataLoader(Subset(dataset, range(n_samples)), batch_size=16, collate_fn=collate)
    out = []
    for batch in loader:
        out.append((batch, predict(model, batch, preset.data), constant_velocity(batch, preset.data)))
    return preset, out


def _cat_inputs(parts: list[WaymoMotionInputs]) -> WaymoMotionInputs:
    fields = WaymoMotionInputs.__dataclass_fields__
    return WaymoMotionInputs(**{f: torch.cat([getattr(p, f) for p in parts]) for f in fields})


@pytest.fixture(scope="module")
def reference(reference_env, tmp_path_factory, shared_data):
    """Builds every case, runs the official code once, and returns (ours, official) per case."""
    from hpp.metrics.suite import EvalSuite, motion_targets

    folder = tmp_path_factory.mktemp("waymo_reference")
    cases, ours = [], {}

    def add_motion(name, inputs, config):
        cases.append(motion_case(name, inputs, config, folder))
        ours[name] = (womd_motion_metrics(inputs, config), config)

    add_motion("synthetic_marginal_2hz", synthetic_inputs(0, CHALLENGE, joint=False), CHALLENGE)
    add_motion("synthetic_marginal_10hz", synthetic_inputs(1, CHALLENGE_10HZ, joint=False), CHALLENGE_10HZ)
    add_motion("synthetic_joint_2hz", synthetic_inputs(2, CHALLENGE, joint=True), CHALLENGE)
    add_motion("synthetic_joint_10hz", synthetic_inputs(3, CHALLENGE_10HZ, joint=True), CHALLENGE_10HZ)

    preset, batches = _real_batches(shared_data)
    cfg = preset.data
    suite = EvalSuite(cfg)
    config = WaymoMotionConfig.for_horizon(cfg.dt, cfg.history_steps, cfg.future_steps)
    config_10hz = WaymoMotionConfig.for_horizon(cfg.dt, cfg.history_steps, cfg.future_steps, 10)
    marginal, marginal_10hz, joint = [], [], []
    occ = {k: [] for k in CASE_ARRAYS}
    occ_ours = OccupancyFlowMetrics()
    for batch, pred, cv in batches:
        suite.update(batch, pred.trajectories, pred.scores, pred.final_plan, pred.occupancy, None, pred.flow)
        targets = motion_targets(batch)
        args = (batch, pred.trajectories, pred.scores, targets)
        marginal.append(womd_inputs_from_batch(*args, config))
        marginal_10hz.append(womd_inputs_from_batch(*args, config_10hz))
        joint.append(womd_inputs_from_batch(*args, config, joint=True))
        # Occupancy: the model's observed occupancy with the constant-velocity flow (the tiny
        # model predicts no flow), a non-trivial occluded channel.
        pred_occ = torch.clamp(cv.occupancy * 0.5 + 0.1 * torch.rand_like(cv.occupancy), 0, 1)
        arrays = dict(
            true_observed=batch.occ_observed,
            true_occluded=batch.occ_occluded,
            true_flow=batch.flow,
            flow_origin=batch.flow_origin_occupancy,
            pred_observed=pred.occupancy,
            pred_occluded=pred_occ,
            pred_flow=cv.flow,
        )
        for key, value in arrays.items():
            occ[key].append(value.to(torch.float32))
        occ_ours.update(
            batch.occ_observed,
            batch.occ_occluded,
            batch.flow,
            batch.flow_origin_occupancy,
            pred.occupancy,
            pred_occ,
            cv.flow,
        )
    add_motion("real_marginal_2hz", _cat_inputs(marginal), config)
    add_motion("real_marginal_10hz", _cat_inputs(marginal_10hz), config_10hz)
    add_motion("real_joint_2hz", _cat_inputs(joint), config)
    occ_arrays = {k: torch.cat(v).numpy() for k, v in occ.items()}
    cases.append(occupancy_case("real_occupancy", folder, **occ_arrays))
    ours["real_occupancy"] = {k: float(v) for k, v in occ_ours.compute().items()}
    syn = synthetic_occupancy(np.random.default_rng(9))
    cases.append(occupancy_case("synthetic_occupancy", folder, **syn))
    syn_ours = OccupancyFlowMetrics()
    syn_ours.update(*(torch.tensor(syn[k]) for k in CASE_ARRAYS))
    ours["synthetic_occupancy"] = {k: float(v) for k, v in syn_ours.compute().items()}
    try:
        official = run_reference(cases, folder)
    except ReferenceUnavailable as error:
        pytest.fail(str(error))
    return ours, official, suite.compute(), config


def synthetic_occupancy(rng, s=4, k=4, h=40, w=48):
    """Blobs that move, flow at sub-cell and multi-cell scale (some pointing outside the grid),
    an empty waypoint (skipped), uint8-like prediction levels and soft predictions."""
    true_obs = np.zeros((s, k, h, w), bool)
    true_occ = np.zeros((s, k, h, w), bool)
    flow = np.zeros((s, k, h, w, 2), np.float32)
    for i in range(s):
        for j in range(k):
            if (i, j) == (1, 2):
                continue  # empty observed waypoint
            for _ in range(3):
                r, c = rng.integers(0, h - 6), rng.integers(0, w - 8)
                true_obs[i, j, r : r + 5, c : c + 7] = True
                flow[i, j, r : r + 5, c : c + 7] = rng.normal(0, 3, 2)
            if rng.random() < 0.6:
                r, c = rng.integers(0, h - 3), rng.integers(0, w - 3)
                true_occ[i, j, r : r + 3, c : c + 3] = True
    origin = np.roll(true_obs | true_occ, 2, axis=-1)
    origin[:, 0] |= true_obs[:, 0]
    pred_obs = np.clip(true_obs * 0.6 + rng.random(true_obs.shape) * 0.5, 0, 1)
    pred_obs[0] = np.round(pred_obs[0] * 255) / 255
    pred_occ = np.clip(true_occ * 0.4 + rng.random(true_occ.shape) * 0.3, 0, 1)
    pred_flow = flow + rng.normal(0, 0.7, flow.shape)
    pred_flow[2, :, :4] = -8.0  # samples beyond the border
    return dict(
        true_observed=true_obs,
        true_occluded=true_occ,
        true_flow=flow,
        flow_origin=origin,
        pred_observed=pred_obs,
        pred_occluded=pred_occ,
        pred_flow=pred_flow.astype(np.float32),
    )


def _assert_tables_match(ours: dict, official: dict, label: str) -> int:
    """Every (breakdown, seconds, metric) agrees to 1e-6 relative; NaN (nothing measured) on our
    side must be -1 or 0 on theirs. Returns how many values were compared."""
    assert set(ours) == set(official), (label, set(ours) ^ set(official))
    compared = 0
    for key in sorted(ours, key=str):
        a, b = ours[key], official[key]
        if math.isnan(a):
            assert math.isnan(b) or b == 0.0, (label, key, a, b)
            continue
        assert not math.isnan(b), (label, key, a, b)
        assert abs(a - b) <= REL * max(abs(a), abs(b)) + ABS, (label, key, a, b)
        compared += 1
    return compared


@pytest.mark.parametrize(
    "case", ["synthetic_marginal_2hz", "synthetic_marginal_10hz", "synthetic_joint_2hz", "synthetic_joint_10hz"]
)
def test_motion_synthetic_8s_matches_official(reference, case):
    ours, official, _, _ = reference
    table, config = ours[case]
    assert config.measure_seconds == (3.0, 5.0, 8.0)
    compared = _assert_tables_match(table, official_motion_table(official[case], config), case)
    assert compared >= 55, compared  # 4 breakdowns x 3 steps x 5 metrics, few empty
    # The cases exercise what they claim: misses, overlaps, and exclusions at 8 s.
    for metric in ("miss_rate", "overlap_rate"):
        assert 0.02 < table[("ALL", 8.0, metric)] < 0.98, (case, metric, table[("ALL", 8.0, metric)])
    assert 0.0 < table[("ALL", 8.0, "mAP")] < 1.0


@pytest.mark.parametrize("case", ["real_marginal_2hz", "real_marginal_10hz", "real_joint_2hz"])
def test_motion_real_val_predictions_match_official(reference, case):
    ours, official, _, _ = reference
    table, config = ours[case]
    assert config.measure_seconds == (3.0,)  # the tiny preset's 3 s horizon
    compared = _assert_tables_match(table, official_motion_table(official[case], config), case)
    assert compared >= 15, compared


def test_eval_suite_prints_the_official_numbers(reference):
    """What `hpp eval` reports (EvalSuite) is the official op's output on the same samples,
    overall and per type, and the last-valid-step minFDE is a separately named key."""
    ours, official, suite_results, config = reference
    table = official_motion_table(official["real_marginal_2hz"], config)
    motion = suite_results["motion"]
    for (breakdown, seconds, metric), value in table.items():
        key = flat_key(breakdown, seconds, metric)
        got = motion[key]
        if math.isnan(value):
            assert math.isnan(got), key
        else:
            assert abs(got - value) <= REL * abs(value) + ABS, (key, got, value)
    for metric in ("minADE", "minFDE", "miss_rate", "overlap_rate", "mAP"):
        assert motion[metric] == motion[f"{metric}@3s"]
    assert "minFDE_last_valid" in motion and motion["minFDE_last_valid"] != motion["minFDE"]
    assert set(BREAKDOWN_TYPES) == {"ALL", "VEHICLE", "PEDESTRIAN", "CYCLIST"}


@pytest.mark.parametrize("case", ["real_occupancy", "synthetic_occupancy"])
def test_occupancy_flow_matches_official(reference, case):
    ours, official, _, _ = reference
    values = official[case]["values"]
    for field, key in OCC_FIELD_KEYS.items():
        theirs = float(np.mean(values[field]))  # per scenario (batch = 1), mean over scenarios
        a = ours[case][key]
        assert abs(a - theirs) <= REL * max(abs(a), abs(theirs)) + ABS, (case, key, a, theirs)
    assert sum(values["num_waypoints_with_flow"]) > 0
    if case == "synthetic_occupancy":
        assert (
            1 in values["num_waypoints_with_observed_occupancy"] or 3 in values["num_waypoints_with_observed_occupancy"]
        )  # the empty waypoint was skipped

"""hpp.metrics.womd without TensorFlow: config per horizon, the op's rules on hand-built
scenes (first K modes by index, exclusion at the measured step, overlap objects), DDP merging
and empty updates. The comparison with Waymo's op itself is test_metrics_waymo_reference.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpp.config import get_data_config
from hpp.metrics.womd import (
    WaymoMotionChallengeMetrics,
    WaymoMotionConfig,
    WaymoMotionInputs,
    flat_key,
    womd_motion_metrics,
)

CONFIG = WaymoMotionConfig(
    prediction_steps_per_second=10, track_future_samples=30, step_configurations=((14, 1.0, 2.0), (29, 1.0, 2.0))
)


def test_config_per_horizon():
    def cfg(name):
        d = get_data_config(name)
        return WaymoMotionConfig.for_horizon(d.dt, d.history_steps, d.future_steps)

    tiny = cfg("tiny")
    assert (tiny.prediction_steps_per_second, tiny.num_prediction_steps, tiny.step_configurations) == (
        2,
        6,
        ((5, 1.0, 2.0),),
    )
    assert tiny.prediction_track_steps() == [15, 20, 25, 30, 35, 40]  # 3 s is track step 40
    assert cfg("womd_occflow").measure_seconds == (3.0, 5.0, 8.0)
    assert cfg("womd_occflow").step_configurations == WaymoMotionConfig().step_configurations
    nus = cfg("nuscenes")  # 2 Hz track, 6 s
    assert (nus.track_steps_per_second, nus.ratio, nus.measure_seconds) == (2, 1, (3.0, 5.0))
    carla = cfg("carla")  # 2 s: not a WOMD step; measured at the horizon with the 3 s thresholds
    assert carla.step_configurations == ((3, 1.0, 2.0),) and carla.measure_seconds == (2.0,)
    assert flat_key("ALL", 2.0, "minFDE") == "minFDE@2s" and flat_key("CYCLIST", 8.0, "mAP") == "mAP@8s/CYCLIST"
    with pytest.raises(ValueError):
        WaymoMotionConfig(track_future_samples=30)  # the 5 s / 8 s steps do not fit
    assert "measurement_step: 15" in WaymoMotionConfig().to_text()


def _scene(k=8, target_valid_at_end=True):
    """One scenario: target 0 driving +x at 10 m/s, agent 1 parked 1 m beside the target's
    path at 2 s, agent 2 appearing only after the current step."""
    tg = CONFIG.num_track_steps
    t = np.arange(tg) - CONFIG.track_history_samples
    gt = np.zeros((1, 3, tg, 7), np.float32)
    gt[0, 0, :, 0] = t * 1.0
    gt[0, 0, :, 5] = 10.0
    gt[0, 1, :, :2] = [20.0, 2.5]
    gt[0, 2, :, :2] = [20.0, 0.0]
    gt[0, :, :, 2:4] = [4.0, 2.0]
    valid = np.ones((1, 3, tg), bool)
    valid[0, 2, : CONFIG.track_history_samples + 1] = False
    if not target_valid_at_end:
        valid[0, 0, -1] = False
    fut = gt[0, 0, CONFIG.prediction_track_steps(), :2]
    pred = np.repeat(fut[None, None, None, None], k, axis=2).copy()  # (1, 1, K, 1, 30, 2)
    pred[0, 0, :, 0, :, 1] += 10.0  # every mode 10 m off laterally ...
    pred[0, 0, k - 1, 0, :, 1] -= 10.0  # ... but the last one, which is perfect
    score = np.arange(1, k + 1, dtype=np.float32)[None, None]  # the perfect mode scores highest
    return dict(
        prediction_trajectory=pred.astype(np.float32),
        prediction_score=score,
        ground_truth_trajectory=gt,
        ground_truth_is_valid=valid,
        prediction_ground_truth_indices=np.zeros((1, 1, 1), np.int64),
        prediction_ground_truth_indices_mask=np.ones((1, 1, 1), bool),
        object_type=np.array([[1, 1, 1]]),
    )


def test_only_the_first_max_predictions_modes_count():
    """The op evaluates the first 6 modes as given (probed on 1.6.7): a perfect 7th mode is
    ignored, even with the highest score; with 6 modes it is mode 5 and counts."""
    res = womd_motion_metrics(WaymoMotionInputs.from_numpy(_scene(k=8)), CONFIG)
    assert res[("ALL", 3.0, "miss_rate")] == 1.0 and res[("ALL", 3.0, "minFDE")] == pytest.approx(10.0)
    res = womd_motion_metrics(WaymoMotionInputs.from_numpy(_scene(k=6)), CONFIG)
    assert res[("ALL", 3.0, "miss_rate")] == 0.0 and res[("ALL", 3.0, "minFDE")] == pytest.approx(0.0, abs=1e-6)
    assert res[("ALL", 3.0, "mAP")] == pytest.approx(1.0)
    assert math.isnan(res[("PEDESTRIAN", 3.0, "minADE")])


def test_invalid_at_measured_step_is_left_out_of_fde_mr_map_only():
    res = womd_motion_metrics(WaymoMotionInputs.from_numpy(_scene(k=6, target_valid_at_end=False)), CONFIG)
    for metric in ("minFDE", "miss_rate", "mAP"):
        assert math.isnan(res[("ALL", 3.0, metric)]), metric
        assert not math.isnan(res[("ALL", 1.5, metric)]), metric
    assert res[("ALL", 3.0, "minADE")] == pytest.approx(0.0, abs=1e-6)
    assert res[("ALL", 3.0, "overlap_rate")] in (0.0, 1.0)


def test_overlap_objects_are_valid_now_and_then():
    # Top mode = the perfect one (highest score): it passes agent 2's box (appears after the
    # current step: ignored) and stays 0.5 m clear of agent 1's box (no overlap).
    res = womd_motion_metrics(WaymoMotionInputs.from_numpy(_scene(k=6)), CONFIG)
    assert res[("ALL", 3.0, "overlap_rate")] == 0.0
    scene = _scene(k=6)
    scene["ground_truth_is_valid"][0, 2] = True  # now valid at the current step too
    assert womd_motion_metrics(WaymoMotionInputs.from_numpy(scene), CONFIG)[("ALL", 3.0, "overlap_rate")] == 1.0
    assert womd_motion_metrics(WaymoMotionInputs.from_numpy(scene), CONFIG)[("ALL", 1.5, "overlap_rate")] == 0.0
    scene["ground_truth_trajectory"][0, 0, :, 2:4] = 0.0  # a box of zero area overlaps nothing
    assert womd_motion_metrics(WaymoMotionInputs.from_numpy(scene), CONFIG)[("ALL", 3.0, "overlap_rate")] == 0.0


def test_states_merge_like_ddp_and_empty_update():
    rng = np.random.default_rng(3)
    scenes = []
    for i in range(4):
        s = _scene(k=6, target_valid_at_end=bool(i % 2))
        s["prediction_trajectory"] = s["prediction_trajectory"] + rng.normal(
            0, 1.5, s["prediction_trajectory"].shape
        ).astype(np.float32)
        s["object_type"] = np.array([[1 + i % 3, 1, 1]])
        scenes.append(WaymoMotionInputs.from_numpy(s))

    def cat(xs):
        return WaymoMotionInputs(
            **{f: torch.cat([getattr(x, f) for x in xs]) for f in WaymoMotionInputs.__dataclass_fields__}
        )

    full = womd_motion_metrics(cat(scenes), CONFIG)
    a, b = WaymoMotionChallengeMetrics(CONFIG), WaymoMotionChallengeMetrics(CONFIG)
    a.update(cat(scenes[:1]))
    b.update(cat(scenes[1:]))
    empty = cat(scenes)
    empty = WaymoMotionInputs(**{f: getattr(empty, f)[:0] for f in WaymoMotionInputs.__dataclass_fields__})
    b.update(empty)
    a.merge_state(b)
    merged = a.compute()
    for key, value in full.items():
        assert merged[key] == pytest.approx(value, nan_ok=True), key

"""Runs Waymo's official metric code on saved arrays. Executed by the *reference* environment's
Python (``.venv-ref``: tensorflow-cpu 2.13.1 + waymo-open-dataset-tf-2-12-0 1.6.7), never
imported by ``hpp`` (which has no TensorFlow): ``python waymo_official.py request.json``.

``request.json``: ``{"out": path, "cases": [case, ...]}`` with

* ``{"name", "kind": "motion", "npz", "config_text"}``: ``py_metrics_ops.motion_metrics`` on
  the op's seven input arrays (``WaymoMotionInputs.numpy()``), run twice: as given (vehicle /
  pedestrian / cyclist breakdowns) and with every object type set to vehicle (every prediction
  pooled, reported as ``ALL``). Result: ``{metric: {breakdown_name: value}}``.
* ``{"name", "kind": "occupancy", "npz"}``: ``occupancy_flow_metrics.compute_occupancy_flow_metrics``
  once per scenario (batch = 1) on ``true_observed``, ``true_occluded``, ``flow_origin``
  ``(S, K, H, W)``, ``true_flow`` ``(S, K, H, W, 2)`` and the predictions ``pred_observed``,
  ``pred_occluded``, ``pred_flow``. Result: ``{field: [value per scenario]}``.

waymo-open-dataset 1.6.7 disabled ``_flow_warp`` (it raised NotImplementedError once
tensorflow-graphics was deprecated). It is replaced here by a TensorFlow restatement of the
pre-2025 code path: pad the origin by one zero cell, shift the indices by one, then
``tensorflow_graphics.image.transformer.sample(BILINEAR, border ZERO, pixel INTEGER)``, which pads
once more and calls ``tfa.image.resampler`` (bilinear; corners outside the image read 0). Every
other line of the metric (AUC, soft IoU, EPE, waypoint skipping, means) is Waymo's.
"""

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402
from google.protobuf import text_format  # noqa: E402
from waymo_open_dataset.metrics.ops import py_metrics_ops  # noqa: E402
from waymo_open_dataset.metrics.python import config_util_py  # noqa: E402
from waymo_open_dataset.protos import motion_metrics_pb2, occupancy_flow_metrics_pb2  # noqa: E402
from waymo_open_dataset.utils import occupancy_flow_grids, occupancy_flow_metrics  # noqa: E402

MOTION_OUTPUTS = ("minADE", "minFDE", "miss_rate", "overlap_rate", "mAP")
MOTION_INPUTS = (
    "prediction_trajectory",
    "prediction_score",
    "ground_truth_trajectory",
    "ground_truth_is_valid",
    "prediction_ground_truth_indices",
    "prediction_ground_truth_indices_mask",
    "object_type",
)
OCC_FIELDS = (
    "vehicles_observed_auc",
    "vehicles_occluded_auc",
    "vehicles_observed_iou",
    "vehicles_occluded_iou",
    "vehicles_flow_epe",
    "vehicles_flow_warped_occupancy_auc",
    "vehicles_flow_warped_occupancy_iou",
    "num_waypoints_with_observed_occupancy",
    "num_waypoints_with_occluded_occupancy",
    "num_waypoints_with_flow",
)


def motion(case):
    config = motion_metrics_pb2.MotionMetricsConfig()
    text_format.Parse(case["config_text"], config)
    names = config_util_py.get_breakdown_names_from_motion_config(config)
    arrays = dict(np.load(case["npz"]))
    result = {m: {} for m in MOTION_OUTPUTS}
    for pooled in (False, True):
        kwargs = {k: tf.convert_to_tensor(arrays[k]) for k in MOTION_INPUTS}
        if pooled:
            kwargs["object_type"] = tf.ones_like(kwargs["object_type"])
        values = py_metrics_ops.motion_metrics(config=config.SerializeToString(), **kwargs)
        for metric, column in zip(MOTION_OUTPUTS, values):
            for name, value in zip(names, column.numpy().tolist()):
                if pooled:
                    if name.startswith("TYPE_VEHICLE_"):
                        result[metric]["ALL_" + name[len("TYPE_VEHICLE_") :]] = value
                else:
                    result[metric][name] = value
    return {"breakdowns": names, "values": result}


def _resampler(image, warp):
    """``tfa.image.resampler``: bilinear sampling of ``image [B, H, W, C]`` at ``warp [B, h, w,
    2]`` (x = column, y = row); each corner outside the image contributes 0."""
    h, w = tf.shape(image)[1], tf.shape(image)[2]
    x, y = warp[..., 0], warp[..., 1]
    x0, y0 = tf.floor(x), tf.floor(y)
    batch = tf.broadcast_to(tf.reshape(tf.range(tf.shape(image)[0]), [-1, 1, 1]), tf.shape(x))
    out = 0.0
    for dy in (0.0, 1.0):
        for dx in (0.0, 1.0):
            xi, yi = x0 + dx, y0 + dy
            weight = (1.0 - tf.abs(x - xi)) * (1.0 - tf.abs(y - yi))
            inside = (xi >= 0) & (yi >= 0) & (xi <= tf.cast(w - 1, tf.float32)) & (yi <= tf.cast(h - 1, tf.float32))
            xc = tf.clip_by_value(tf.cast(xi, tf.int32), 0, w - 1)
            yc = tf.clip_by_value(tf.cast(yi, tf.int32), 0, h - 1)
            value = tf.gather_nd(image, tf.stack([batch, yc, xc], -1))
            out = out + value * tf.expand_dims(weight * tf.cast(inside, tf.float32), -1)
    return out


def _tfg_sample_zero_border_integer(image, warp):
    """``tensorflow_graphics.image.transformer.sample(BILINEAR, BorderType.ZERO, PixelType.INTEGER)``."""
    image = tf.pad(image, [[0, 0], [1, 1], [1, 1], [0, 0]])
    return _resampler(image, warp + 1.0)


def _flow_warp_pre2025(config, true_waypoints, pred_waypoints):
    """Waymo's ``_flow_warp`` before 1.6.x disabled it (same lines, then the sampler above)."""
    h = tf.range(config.grid_height_cells, dtype=tf.float32)
    w = tf.range(config.grid_width_cells, dtype=tf.float32)
    h_idx, w_idx = tf.meshgrid(h, w)
    identity_indices = tf.stack((tf.transpose(w_idx), tf.transpose(h_idx)), axis=-1)
    warped = []
    for k in range(config.num_waypoints):
        origin = true_waypoints.vehicles.flow_origin_occupancy[k]
        pred_flow = pred_waypoints.vehicles.flow[k]
        indices = identity_indices + pred_flow
        origin = tf.pad(origin, [[0, 0], [1, 1], [1, 1], [0, 0]])
        indices = indices + 1
        warped.append(_tfg_sample_zero_border_integer(origin, indices))
    return warped


def occupancy(case):
    occupancy_flow_metrics._flow_warp = _flow_warp_pre2025
    a = dict(np.load(case["npz"]))
    s, k, h, w = a["true_observed"].shape
    config = occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig(
        num_waypoints=k, grid_height_cells=h, grid_width_cells=w
    )
    result = {f: [] for f in OCC_FIELDS}
    grid = lambda x, i, j: tf.convert_to_tensor(x[i, j][None, ..., None] if x.ndim == 4 else x[i, j][None])  # noqa: E731
    for i in range(s):
        true_wp, pred_wp = occupancy_flow_grids.WaypointGrids(), occupancy_flow_grids.WaypointGrids()
        for j in range(k):
            true_wp.vehicles.observed_occupancy.append(grid(a["true_observed"].astype(np.float32), i, j))
            true_wp.vehicles.occluded_occupancy.append(grid(a["true_occluded"].astype(np.float32), i, j))
            true_wp.vehicles.flow.append(grid(a["true_flow"].astype(np.float32), i, j))
            true_wp.vehicles.flow_origin_occupancy.append(grid(a["flow_origin"].astype(np.float32), i, j))
            pred_wp.vehicles.observed_occupancy.append(grid(a["pred_observed"].astype(np.float32), i, j))
            pred_wp.vehicles.occluded_occupancy.append(grid(a["pred_occluded"].astype(np.float32), i, j))
            pred_wp.vehicles.flow.append(grid(a["pred_flow"].astype(np.float32), i, j))
        metrics = occupancy_flow_metrics.compute_occupancy_flow_metrics(config, true_wp, pred_wp)
        for f in OCC_FIELDS:
            result[f].append(float(getattr(metrics, f)))
    return {"values": result}


def main(path):
    with open(path) as handle:
        request = json.load(handle)
    out = {"versions": {"tensorflow": tf.__version__}}
    for case in request["cases"]:
        out[case["name"]] = motion(case) if case["kind"] == "motion" else occupancy(case)
    with open(request["out"], "w") as handle:
        json.dump(out, handle)


if __name__ == "__main__":
    main(sys.argv[1])

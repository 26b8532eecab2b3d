"""WOMD motion-challenge metrics with the semantics of Waymo's official op
(``waymo_open_dataset.metrics.ops.py_metrics_ops.motion_metrics``, waymo-open-dataset 1.6.7;
``motion_metrics.cc``, ``motion_metrics_utils.cc``, ``ops/utils.cc``; spec §2.1).

Inputs are the op's own tensors (:class:`WaymoMotionInputs`), so the same arrays can be handed to
the official op in the reference environment (``hpp.metrics.reference``) and to ours.

Rules of the official op reproduced here (each decides numbers):

* Prediction step ``i`` is track step ``(i + 1) * ratio + track_history_samples`` with
  ``ratio = track_steps_per_second / prediction_steps_per_second``; the challenge predicts at
  2 Hz (16 steps for 8 s) and measures at steps 5 / 9 / 15 (3 / 5 / 8 s).
* Only the first ``max_predictions`` (6) modes **in the given order** are evaluated (the op does
  not sort by score: pass modes sorted by confidence, as :func:`womd_inputs_from_batch` does).
* minADE@s: per mode, each agent's mean error over its valid steps ``<= s``, averaged over the
  agents of the joint prediction (invalid if one agent has no valid step), min over modes.
* minFDE@s, miss rate@s and mAP@s measure at step ``s`` only; a prediction whose ground truth
  is invalid there is **left out** (no 0, no last-valid fallback).
* Miss: a mode matches when every agent's displacement, rotated into the GT heading at ``s`` and
  divided by the speed scale of the agent's current speed (0.5 below 1.4 m/s, 1.0 above 11 m/s,
  linear between), is within the (lateral, longitudinal) thresholds.
* Overlap rate@s: the highest-confidence mode only; its boxes (heading from the predicted
  positions, length / width from the agent's GT state at that step) against the GT boxes of every
  other object valid at the current step and at that step, for steps ``0..s``; every prediction
  counts (no validity exclusion). Boxes of zero area never overlap (the op tests area > 0).
* mAP@s: trajectory bucket from ``ClassifyTrack`` of the GT (current state to the last valid
  state of the whole track; joint predictions take the highest-priority bucket among their
  agents; right U-turns binned with right turns); modes sorted by **raw** confidence, only the
  first matching mode is a true positive; AP per bucket over the whole dataset (VOC all-points,
  false positives first on ties), mean over buckets with samples.
* Object type of a prediction: the highest-priority type among its agents (cyclist >
  pedestrian > vehicle > other). The op reports vehicle / pedestrian / cyclist; ``ALL`` here is
  every prediction pooled (the op's ``AccumulateAcrossTypes``; equal to the op run with every
  type set to vehicle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torchmetrics import Metric

from hpp.metrics.motion import (
    TRAJECTORY_TYPES,
    average_precision,
    boxes_overlap,
    classify_trajectory,
    heading_from_positions,
)

#: Output breakdowns: WOMD ObjectType value per name (``ALL`` pools every prediction).
BREAKDOWN_TYPES = {"ALL": None, "VEHICLE": 1, "PEDESTRIAN": 2, "CYCLIST": 3}
#: Metric names, in the op's output order.
WOMD_METRICS = ("minADE", "minFDE", "miss_rate", "overlap_rate", "mAP")
#: ``GetObjectTypePriority`` indexed by ObjectType (UNSET, VEHICLE, PEDESTRIAN, CYCLIST, OTHER).
_OBJECT_PRIORITY = (0, 2, 3, 4, 1)
#: ``GetTrajectoryTypePriority`` indexed by :data:`TRAJECTORY_TYPES`.
_TRAJECTORY_PRIORITY = (0, 1, 3, 2, 6, 5, 7, 4)
_NUM_OBJECT_TYPES = 5
_CHALLENGE_SECONDS = ((3.0, 1.0, 2.0), (5.0, 1.8, 3.6), (8.0, 3.0, 6.0))


@dataclass(frozen=True)
class WaymoMotionConfig:
    """``MotionMetricsConfig`` (defaults: ``GetChallengeConfig``). ``step_configurations`` holds
    ``(measurement_step, lateral_miss_threshold, longitudinal_miss_threshold)`` with the step in
    prediction steps."""

    track_steps_per_second: int = 10
    prediction_steps_per_second: int = 2
    track_history_samples: int = 10
    track_future_samples: int = 80
    speed_lower_bound: float = 1.4
    speed_upper_bound: float = 11.0
    speed_scale_lower: float = 0.5
    speed_scale_upper: float = 1.0
    step_configurations: tuple[tuple[int, float, float], ...] = ((5, 1.0, 2.0), (9, 1.8, 3.6), (15, 3.0, 6.0))
    max_predictions: int = 6

    def __post_init__(self):
        if self.track_steps_per_second % self.prediction_steps_per_second:
            raise ValueError("track_steps_per_second must be a multiple of prediction_steps_per_second")
        for step, _, _ in self.step_configurations:
            if not 0 <= step < self.num_prediction_steps:
                raise ValueError(f"measurement step {step} outside the {self.num_prediction_steps} prediction steps")

    @property
    def ratio(self) -> int:
        return self.track_steps_per_second // self.prediction_steps_per_second

    @property
    def num_prediction_steps(self) -> int:
        return self.track_future_samples * self.prediction_steps_per_second // self.track_steps_per_second

    @property
    def num_track_steps(self) -> int:
        return self.track_history_samples + 1 + self.track_future_samples

    @property
    def measure_seconds(self) -> tuple[float, ...]:
        return tuple((s + 1) / self.prediction_steps_per_second for s, _, _ in self.step_configurations)

    def prediction_track_steps(self) -> list[int]:
        """Track step of each prediction step (``PredictionToTrack``)."""
        return [(i + 1) * self.ratio + self.track_history_samples for i in range(self.num_prediction_steps)]

    def future_indices(self) -> list[int]:
        """Index into a future that starts one track step after the current one, per prediction
        step (10 Hz track, 2 Hz prediction: 4, 9, 14, ...)."""
        return [(i + 1) * self.ratio - 1 for i in range(self.num_prediction_steps)]

    def to_text(self) -> str:
        """The config as protobuf text (for ``MotionMetricsConfig`` in the reference env)."""
        lines = [
            f"track_steps_per_second: {self.track_steps_per_second}",
            f"prediction_steps_per_second: {self.prediction_steps_per_second}",
            f"track_history_samples: {self.track_history_samples}",
            f"track_future_samples: {self.track_future_samples}",
            f"speed_lower_bound: {self.speed_lower_bound!r}",
            f"speed_upper_bound: {self.speed_upper_bound!r}",
            f"speed_scale_lower: {self.speed_scale_lower!r}",
            f"speed_scale_upper: {self.speed_scale_upper!r}",
        ]
        for step, lat, lon in self.step_configurations:
            lines.append(
                f"step_configurations {{ measurement_step: {step} lateral_miss_threshold: "
                f"{lat!r} longitudinal_miss_threshold: {lon!r} }}"
            )
        lines.append(f"max_predictions: {self.max_predictions}")
        return "\n".join(lines)

    @classmethod
    def for_horizon(
        cls, dt: float, history_steps: int, future_steps: int, prediction_steps_per_second: int = 2
    ) -> "WaymoMotionConfig":
        """Challenge config for a track of ``history_steps`` (current included) and
        ``future_steps`` steps of ``dt`` seconds: the 3 / 5 / 8 s measurement steps that fit.
        A horizon shorter than 3 s is measured at its last prediction step with the 3 s
        thresholds (not a WOMD step; its keys carry the horizon, e.g. ``@2s``)."""
        track_hz = int(round(1.0 / dt))
        pred_hz = prediction_steps_per_second if track_hz % prediction_steps_per_second == 0 else track_hz
        pred_hz = min(pred_hz, track_hz)
        num_pred = future_steps * pred_hz // track_hz
        if num_pred < 1:
            raise ValueError(f"a {future_steps}-step future at {track_hz} Hz has no {pred_hz} Hz step")
        steps = tuple(
            (int(round(s * pred_hz)) - 1, lat, lon)
            for s, lat, lon in _CHALLENGE_SECONDS
            if int(round(s * pred_hz)) <= num_pred
        )
        if not steps:
            _, lat, lon = _CHALLENGE_SECONDS[0]
            steps = ((num_pred - 1, lat, lon),)
        return cls(
            track_steps_per_second=track_hz,
            prediction_steps_per_second=pred_hz,
            track_history_samples=history_steps - 1,
            track_future_samples=future_steps,
            step_configurations=steps,
        )


@dataclass
class WaymoMotionInputs:
    """The official op's input tensors (``B`` scenarios, ``M`` predictions of ``N`` agents each,
    ``K`` modes, ``TP`` prediction steps, ``A`` ground-truth agents of ``TG`` track steps).

    Attributes:
        prediction_trajectory: ``(B, M, K, N, TP, 2)`` float32.
        prediction_score: ``(B, M, K)`` float32.
        ground_truth_trajectory: ``(B, A, TG, 7)`` float32 [x, y, length, width, heading, vx, vy].
        ground_truth_is_valid: ``(B, A, TG)`` bool.
        prediction_ground_truth_indices: ``(B, M, N)`` int64 agent of each predicted trajectory.
        prediction_ground_truth_indices_mask: ``(B, M, N)`` bool.
        object_type: ``(B, A)`` int64 WOMD ObjectType.
    """

    prediction_trajectory: torch.Tensor
    prediction_score: torch.Tensor
    ground_truth_trajectory: torch.Tensor
    ground_truth_is_valid: torch.Tensor
    prediction_ground_truth_indices: torch.Tensor
    prediction_ground_truth_indices_mask: torch.Tensor
    object_type: torch.Tensor

    def numpy(self) -> dict[str, np.ndarray]:
        """The arrays with the dtypes the op takes (keyword names of ``motion_metrics``)."""
        dtypes = {
            "prediction_trajectory": np.float32,
            "prediction_score": np.float32,
            "ground_truth_trajectory": np.float32,
            "ground_truth_is_valid": np.bool_,
            "prediction_ground_truth_indices": np.int64,
            "prediction_ground_truth_indices_mask": np.bool_,
            "object_type": np.int64,
        }
        return {k: getattr(self, k).detach().cpu().numpy().astype(t) for k, t in dtypes.items()}

    @classmethod
    def from_numpy(cls, arrays: dict) -> "WaymoMotionInputs":
        return cls(**{k: torch.as_tensor(np.asarray(arrays[k])) for k in cls.__dataclass_fields__})


# ---------------------------------------------------------------------------------------------
# From HPP batches
# ---------------------------------------------------------------------------------------------


def womd_ground_truth(batch, future_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(B, N_A, T_h + T, 7)`` float32 track and ``(B, N_A, T_h + T)`` validity of a batch, in
    the op's column order. Future steps take the box size of the current step (the data keeps
    no future size) where valid; invalid steps are all zero, so a predicted box at a step where
    its own agent is invalid has zero area and overlaps nothing."""
    hist = batch.agent_history.to(torch.float32)
    hv = batch.agent_history_valid.to(torch.bool)
    fut = batch.agent_future[:, :, :future_steps].to(torch.float32)
    fv = batch.agent_future_valid[:, :, :future_steps].to(torch.bool)
    h_track = torch.stack(
        [
            hist[..., 0],
            hist[..., 1],
            hist[..., 6],
            hist[..., 7],
            torch.atan2(hist[..., 3], hist[..., 2]),
            hist[..., 4],
            hist[..., 5],
        ],
        -1,
    )
    size = hist[:, :, -1:, 6:8].expand(-1, -1, fut.shape[2], -1)
    f_track = torch.cat([fut[..., :2], size, fut[..., 2:5]], -1)
    track = torch.cat([h_track * hv.unsqueeze(-1), f_track * fv.unsqueeze(-1)], 2)
    return track, torch.cat([hv, fv], 2)


def womd_inputs_from_batch(
    batch,
    predictions: torch.Tensor,
    scores: Optional[torch.Tensor],
    targets: torch.Tensor,
    config: WaymoMotionConfig,
    joint: bool = False,
) -> WaymoMotionInputs:
    """Op inputs for the targets of an :class:`~hpp.data.batch.HPPBatch`.

    Args:
        predictions: ``(B, N_A, M, T, 2)`` agent futures at the track rate (``T`` >=
            ``config.track_future_samples``), in the frame of ``batch.agent_future``.
        scores: ``(B, N_A, M)`` mode confidences or None (all equal).
        targets: ``(B, N_A)`` bool agents to evaluate.
        joint: False: one scenario per target (``B' = #targets, M = N = 1``); the scenario's
            other agents are the overlap objects. True: one joint prediction of all targets per
            sample (``N = N_A``, non-targets masked out; samples without a target dropped), mode confidence =
            the mean of the targets' confidences.
    Modes are sorted by confidence (descending, stable) so the op's "first ``max_predictions``"
    are the most confident ones. Agents with no valid step are moved behind the others, since
    the op drops them from its track list and would shift every later index.
    """
    f = config.track_future_samples
    track, valid = womd_ground_truth(batch, f)
    b, n_a, m = predictions.shape[:3]
    pred = predictions[..., config.future_indices(), :2].to(torch.float32)
    score = torch.ones(b, n_a, m) if scores is None else scores.to(torch.float32)
    order = torch.argsort(-score, dim=-1, stable=True)
    score = torch.gather(score, -1, order)
    pred = torch.gather(pred, 2, order.view(b, n_a, m, 1, 1).expand_as(pred))
    # Agents with a valid step first (stable), so the op's track list keeps our indices.
    perm = torch.argsort((~valid.any(-1)).to(torch.int8), dim=1, stable=True)  # (B, N_A)
    inv = torch.argsort(perm, dim=1)
    rows = torch.arange(b).unsqueeze(1)
    track, valid = track[rows, perm], valid[rows, perm]
    obj_type = batch.agent_type.to(torch.int64)[rows, perm]
    targets = targets.to(torch.bool)
    if not joint:
        bi, ai = targets.nonzero(as_tuple=True)
        return WaymoMotionInputs(
            prediction_trajectory=pred[bi, ai][:, None, :, None],
            prediction_score=score[bi, ai][:, None],
            ground_truth_trajectory=track[bi],
            ground_truth_is_valid=valid[bi],
            prediction_ground_truth_indices=inv[bi, ai].view(-1, 1, 1),
            prediction_ground_truth_indices_mask=torch.ones(len(bi), 1, 1, dtype=torch.bool),
            object_type=obj_type[bi],
        )
    keep = targets.any(-1)
    tgt = targets[keep]
    slot = torch.argsort((~tgt).to(torch.int8), dim=1, stable=True)  # targets first
    mask = torch.gather(tgt, 1, slot)
    kb = keep.nonzero(as_tuple=True)[0]
    p = pred[kb.unsqueeze(1), slot]  # (B', N, M, TP, 2)
    s = score[kb.unsqueeze(1), slot]  # (B', N, M) after per-agent sorting
    # Joint mode k = every target's k-th most confident mode; its confidence is their mean.
    joint_score = (s * mask.unsqueeze(-1)).sum(1) / mask.sum(1, keepdim=True).clamp_min(1)
    return WaymoMotionInputs(
        prediction_trajectory=p.permute(0, 2, 1, 3, 4)[:, None],
        prediction_score=joint_score[:, None],
        ground_truth_trajectory=track[kb],
        ground_truth_is_valid=valid[kb],
        prediction_ground_truth_indices=torch.gather(inv[kb], 1, slot)[:, None],
        prediction_ground_truth_indices_mask=mask[:, None],
        object_type=obj_type[kb],
    )


# ---------------------------------------------------------------------------------------------
# Per-prediction statistics
# ---------------------------------------------------------------------------------------------


def womd_prediction_stats(inputs: WaymoMotionInputs, config: WaymoMotionConfig) -> dict[str, torch.Tensor]:
    """Statistics of every joint prediction (``G = B * M`` rows, ``S`` measurement steps).

    Returns:
        ``object_type (G,)`` (the prediction's type by priority), ``present (G,)`` (has an
        agent), ``ade``/``ade_ok``, ``fde``/``fde_ok``, ``miss``, ``overlap`` ``(G, S)``,
        ``trajectory_type (G,)`` / ``type_ok (G,)`` for mAP, ``score (G, K')`` raw confidences
        in mAP order, ``is_tp (G, S, K')`` first-match true positives in that order.
    """
    cfg = config
    # The op reads float32 and computes in double: round to float32 first, then widen.
    pred = inputs.prediction_trajectory.to(torch.float32).to(torch.float64)
    k_all = pred.shape[2]
    kk = min(k_all, cfg.max_predictions)
    pred = pred[:, :, :kk]
    raw_score = inputs.prediction_score.to(torch.float32)
    gt = inputs.ground_truth_trajectory.to(torch.float32).to(torch.float64)
    valid = inputs.ground_truth_is_valid.to(torch.bool)
    idx = inputs.prediction_ground_truth_indices.to(torch.int64)
    mask = inputs.prediction_ground_truth_indices_mask.to(torch.bool)
    b, m, _, n, tp, _ = pred.shape
    if tp != cfg.num_prediction_steps or gt.shape[2] != cfg.num_track_steps:
        raise ValueError(
            f"inputs have {tp} prediction / {gt.shape[2]} track steps; the config "
            f"wants {cfg.num_prediction_steps} / {cfg.num_track_steps}"
        )
    h = cfg.track_history_samples
    ts = torch.tensor(cfg.prediction_track_steps())
    rows = torch.arange(b).view(b, 1, 1)
    ag = gt[rows, idx]  # (B, M, N, TG, 7)
    av = valid[rows, idx] & mask.unsqueeze(-1)
    gp, vp = ag[..., ts, :], av[..., ts]  # (B, M, N, TP, ...)
    d = torch.linalg.vector_norm(pred - gp[..., :2].unsqueeze(2), dim=-1)  # (B, M, K, N, TP)
    n_mask = mask.sum(-1)  # (B, M)
    present = n_mask > 0
    speed = torch.hypot(ag[..., h, 5], ag[..., h, 6])
    frac = ((speed - cfg.speed_lower_bound) / (cfg.speed_upper_bound - cfg.speed_lower_bound)).clamp(0, 1)
    scale = cfg.speed_scale_lower + (cfg.speed_scale_upper - cfg.speed_scale_lower) * frac  # (B, M, N)

    # Overlap: highest normalised confidence among the first K (first one on ties).
    conf = raw_score[:, :, :kk].to(torch.float64)
    total = raw_score.to(torch.float64).sum(-1, keepdim=True)
    conf = torch.where(total == 0, torch.ones_like(conf), conf / torch.where(total == 0, 1.0, total))
    top = conf.argmax(-1)  # torch returns the first maximal index
    ptop = torch.gather(pred, 2, top.view(b, m, 1, 1, 1, 1).expand(b, m, 1, n, tp, 2))[:, :, 0]
    pbox = torch.cat([ptop, heading_from_positions(ptop).unsqueeze(-1), gp[..., 2:4]], -1)
    other = gt[:, :, ts][..., [0, 1, 4, 2, 3]]  # (B, A, TP, 5)
    other_ok = valid[:, :, ts] & valid[:, :, h : h + 1]
    hit = boxes_overlap(pbox.unsqueeze(3), other.view(b, 1, 1, *other.shape[1:]))  # (B, M, N, A, TP)
    nonzero = lambda box: (box[..., 3] > 0) & (box[..., 4] > 0)  # noqa: E731
    hit = hit & nonzero(pbox).unsqueeze(3) & nonzero(other).view(b, 1, 1, *other.shape[1:3])
    not_self = torch.arange(gt.shape[1]).view(1, 1, 1, -1) != idx.unsqueeze(-1)  # (B, M, N, A)
    hit = hit & other_ok.view(b, 1, 1, *other_ok.shape[1:]) & (not_self & mask.unsqueeze(-1)).unsqueeze(-1)
    hit_step = hit.flatten(2, 3).any(2)  # (B, M, TP)

    # mAP bucket (ClassifyTrack on the whole track, highest priority among the agents).
    steps = torch.arange(gt.shape[2])
    later = av & (steps > h)
    last = torch.where(later, steps, torch.full_like(steps, -1)).amax(-1)  # (B, M, N)
    has_type = (last >= 0) & av[..., h]
    end = torch.gather(ag, 3, last.clamp_min(0).view(b, m, n, 1, 1).expand(b, m, n, 1, 7))[..., 0, :]
    start = ag[..., h, :]
    tt = classify_trajectory(
        start[..., :2],
        start[..., 4],
        start[..., 5:7],
        end[..., :2],
        end[..., 4],
        end[..., 5:7],
        merge_right_u_turn=False,
    )
    prio = torch.tensor(_TRAJECTORY_PRIORITY)[tt]
    best = torch.where(has_type, prio, torch.full_like(prio, -1)).amax(-1)  # (B, M)
    type_ok = best >= 0
    from_prio = torch.argsort(torch.tensor(_TRAJECTORY_PRIORITY))
    traj_type = from_prio[best.clamp_min(0)]
    right_u, right = TRAJECTORY_TYPES.index("RIGHT_U_TURN"), TRAJECTORY_TYPES.index("RIGHT_TURN")
    traj_type = torch.where(traj_type == right_u, torch.full_like(traj_type, right), traj_type)
    otype = inputs.object_type.to(torch.int64)[rows, idx]  # (B, M, N)
    oprio = torch.tensor(_OBJECT_PRIORITY)[otype.clamp(0, _NUM_OBJECT_TYPES - 1)]
    obest = torch.where(mask, oprio, torch.zeros_like(oprio)).amax(-1)
    obj_type = torch.argsort(torch.tensor(_OBJECT_PRIORITY))[obest]
    map_order = torch.argsort(-raw_score[:, :, :kk], dim=-1, stable=True)  # (B, M, K')

    out = {k: [] for k in ("ade", "ade_ok", "fde", "fde_ok", "miss", "overlap", "is_tp")}
    m_f = mask.to(torch.float64).unsqueeze(2)  # (B, M, 1, N)
    denom = n_mask.clamp_min(1).view(b, m, 1).to(torch.float64)
    for step, lat_thr, lon_thr in cfg.step_configurations:
        upto = vp[..., : step + 1]
        n_valid = upto.sum(-1)  # (B, M, N)
        ade_kn = (d[..., : step + 1] * upto.unsqueeze(2)).sum(-1) / n_valid.clamp_min(1).unsqueeze(2)
        out["ade"].append(((ade_kn * m_f).sum(-1) / denom).amin(-1))
        out["ade_ok"].append(((n_valid > 0) | ~mask).all(-1) & present)
        fde_ok = (vp[..., step] | ~mask).all(-1) & present
        out["fde"].append(((d[..., step] * m_f).sum(-1) / denom).amin(-1))
        out["fde_ok"].append(fde_ok)
        disp = pred[..., step, :] - gp[..., step, :2].unsqueeze(2)  # (B, M, K, N, 2)
        hd = gp[..., step, 4].unsqueeze(2)
        c, s = torch.cos(hd), torch.sin(hd)
        lon = (disp[..., 0] * c + disp[..., 1] * s) / scale.unsqueeze(2)
        lat = (-disp[..., 0] * s + disp[..., 1] * c) / scale.unsqueeze(2)
        match = ((lat.abs() <= lat_thr) & (lon.abs() <= lon_thr)) | ~mask.unsqueeze(2)
        match = match.all(-1)  # (B, M, K)
        out["miss"].append(~match.any(-1))
        out["overlap"].append(hit_step[..., : step + 1].any(-1))
        sorted_match = torch.gather(match, -1, map_order)
        out["is_tp"].append(sorted_match & (sorted_match.cumsum(-1) == 1))
    res = {k: torch.stack(v, 2).flatten(0, 1) for k, v in out.items()}  # (G, S[, K'])
    res.update(
        object_type=obj_type.flatten(),
        present=present.flatten(),
        trajectory_type=traj_type.flatten(),
        type_ok=type_ok.flatten(),
        score=torch.gather(raw_score[:, :, :kk], -1, map_order).flatten(0, 1).to(torch.float64),
    )
    return res


# ---------------------------------------------------------------------------------------------
# Dataset accumulation
# ---------------------------------------------------------------------------------------------


class WaymoMotionChallengeMetrics(Metric):
    """WOMD minADE / minFDE / miss rate / overlap rate / mAP per object type and measurement
    step, accumulated over the dataset like the official op (sums per (type, step); mAP samples
    concatenated, so DDP's sum / cat reduction is exact).

    ``update(inputs: WaymoMotionInputs)``; ``compute()`` -> ``{(breakdown, seconds, metric):
    value}`` with breakdown in :data:`BREAKDOWN_TYPES` (NaN where nothing was measured; the op
    prints -1 for a type without predictions).
    """

    full_state_update = False

    def __init__(self, config: WaymoMotionConfig = WaymoMotionConfig(), **kwargs):
        super().__init__(**kwargs)
        self.config = config
        shape = (_NUM_OBJECT_TYPES, len(config.step_configurations))
        for name in ("ade_sum", "ade_count", "fde_sum", "fde_count", "miss_sum", "overlap_sum", "overlap_count"):
            self.add_state(name, torch.zeros(shape, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_gt", torch.zeros(*shape, len(TRAJECTORY_TYPES), dtype=torch.float64), dist_reduce_fx="sum")
        for name in ("sample_score", "sample_tp", "sample_key"):
            self.add_state(name, [], dist_reduce_fx="cat")

    def update(self, inputs: WaymoMotionInputs) -> None:
        st = womd_prediction_stats(inputs, self.config)
        present = st["present"]
        ot = st["object_type"][present]
        s_count = len(self.config.step_configurations)

        def add(state: torch.Tensor, values: torch.Tensor) -> None:  # values (G', S)
            flat = (ot.unsqueeze(1) * s_count + torch.arange(s_count)).reshape(-1)
            state += (
                torch.bincount(flat, values.reshape(-1).to(torch.float64), minlength=state.numel())
                .reshape(state.shape)
                .to(state)
            )

        sel = lambda k: st[k][present]  # noqa: E731
        ade_ok, fde_ok = sel("ade_ok"), sel("fde_ok")
        add(self.ade_sum, torch.where(ade_ok, sel("ade"), 0.0))
        add(self.ade_count, ade_ok)
        add(self.fde_sum, torch.where(fde_ok, sel("fde"), 0.0))
        add(self.fde_count, fde_ok)
        add(self.miss_sum, sel("miss") & fde_ok)
        add(self.overlap_sum, sel("overlap"))
        add(self.overlap_count, torch.ones_like(fde_ok))
        # mAP: one (confidence, tp) sample per mode of each measured prediction with a bucket.
        measured = fde_ok & sel("type_ok").unsqueeze(1)  # (G', S)
        g_i, s_i = measured.nonzero(as_tuple=True)
        tt = sel("trajectory_type")[g_i]
        key = (ot[g_i] * s_count + s_i) * len(TRAJECTORY_TYPES) + tt
        self.num_gt += torch.bincount(key, minlength=self.num_gt.numel()).reshape(self.num_gt.shape).to(self.num_gt)
        kk = st["score"].shape[1]
        self.sample_score.append(sel("score")[g_i].reshape(-1))
        self.sample_tp.append(sel("is_tp")[g_i, s_i].reshape(-1).to(torch.float64))
        self.sample_key.append(key.repeat_interleave(kk).to(torch.float64))

    def compute(self) -> dict[tuple[str, float, str], float]:
        def cat(x):
            if isinstance(x, list) and x:
                return torch.cat(x)
            return x if isinstance(x, torch.Tensor) else torch.zeros(0, dtype=torch.float64)

        score, tp, key = cat(self.sample_score), cat(self.sample_tp) > 0.5, cat(self.sample_key).to(torch.int64)
        nt = len(TRAJECTORY_TYPES)
        out: dict[tuple[str, float, str], float] = {}
        for name, otype in BREAKDOWN_TYPES.items():
            types = list(range(_NUM_OBJECT_TYPES)) if otype is None else [otype]
            pick = lambda state: state[types].sum(0)  # noqa: E731
            for j, sec in enumerate(self.config.measure_seconds):
                ade_n, fde_n, ov_n = pick(self.ade_count)[j], pick(self.fde_count)[j], pick(self.overlap_count)[j]
                div = lambda a, c: float(a / c) if c > 0 else math.nan  # noqa: E731
                out[(name, sec, "minADE")] = div(pick(self.ade_sum)[j], ade_n)
                out[(name, sec, "minFDE")] = div(pick(self.fde_sum)[j], fde_n)
                out[(name, sec, "miss_rate")] = div(pick(self.miss_sum)[j], fde_n)
                out[(name, sec, "overlap_rate")] = div(pick(self.overlap_sum)[j], ov_n)
                aps = []
                for bucket in range(nt):
                    keys = torch.tensor([(t * len(self.config.step_configurations) + j) * nt + bucket for t in types])
                    in_bucket = torch.isin(key, keys)
                    if in_bucket.any():
                        num_gt = int(self.num_gt.reshape(-1)[keys].sum())
                        aps.append(average_precision(score[in_bucket], tp[in_bucket], num_gt))
                out[(name, sec, "mAP")] = sum(aps) / len(aps) if aps else math.nan
        return out


def womd_motion_metrics(
    inputs: WaymoMotionInputs, config: WaymoMotionConfig = WaymoMotionConfig()
) -> dict[tuple[str, float, str], float]:
    """:class:`WaymoMotionChallengeMetrics` on one set of inputs treated as the whole dataset."""
    metric = WaymoMotionChallengeMetrics(config)
    metric.update(inputs)
    return metric.compute()


def flat_key(breakdown: str, seconds: float, metric: str) -> str:
    """``minFDE@3s`` for ``ALL``, ``minFDE@3s/VEHICLE`` per type."""
    return f"{metric}@{seconds:g}s" + ("" if breakdown == "ALL" else f"/{breakdown}")

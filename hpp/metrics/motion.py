"""Trajectory-prediction metrics: marginal minADE/minFDE, joint JADE/JFDE, top-mode ADE/FDE and
the WOMD motion-challenge metrics (spec §2.1, §2.3, §2.6).

Shapes: ``A`` agents, ``M`` modes, ``T`` steps. Positions in metres, same frame for prediction
and ground truth. Invalid ground-truth steps never contribute.

Conventions:

* :func:`min_ade` / :func:`min_fde` are *marginal*: every agent picks its own best mode
  (``min_m``), then the mean over agents that have a valid step. ``min_fde`` measures at each
  agent's last valid step (UniAD's ``min_fde``; ``final_step="last"`` measures at step ``T-1`` and
  drops agents invalid there, the WOMD/ViP3D rule).
* :func:`joint_ade` / :func:`joint_fde` (Weng et al. 2023, ``joint-metrics-matter``
  ``compute_ADE_joint``/``compute_FDE_joint``; WOMD's joint minADE) share one mode index across
  all agents of the scene: per-agent errors are averaged over agents *before* the min over modes,
  so ``min_ade <= joint_ade`` always. The reference code has no masks; we average each agent over
  its valid steps and leave out agents with no valid step (WOMD would instead drop the whole
  joint prediction).
* :func:`top_mode_ade_fde` is GameFormer/DIPP's "prediction error": the top-*scored* mode, not the
  min over modes. ``convention="gameformer"`` reproduces their ``np.mean`` over all ``T`` steps
  with invalid steps counted as 0 and FDE at step ``T-1`` (0 if invalid); the default
  ``"masked"`` averages over valid steps only.
* :func:`waymo_motion_metrics` follows ``motion_metrics.cc`` (WOMD challenge config): per
  measurement step ``s`` its own best mode; minADE over valid steps ``<= s``; minFDE/MR/mAP at
  step ``s`` only; miss thresholds in the GT heading frame at ``s``, scaled by the current speed
  (0.5 below 1.4 m/s, 1.0 above 11 m/s, linear between); only the ``max_predictions`` (6)
  highest-confidence modes; confidences normalised to sum 1 per prediction; mAP over trajectory
  buckets (``ClassifyTrack``, 2024 thresholds, right U-turn merged into right turn) accumulated
  over the whole dataset (never per batch: waymo#545). This older per-step API normalises the
  confidences for mAP and buckets joint predictions by their first agent; the official op's
  exact semantics (raw confidences, bucket priorities, overlap rate, per-type breakdowns) are in
  :mod:`hpp.metrics.womd`, which ``hpp eval`` uses and which is cross-checked against the op.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torchmetrics import Metric

from hpp.metrics._common import ArrayLike, as_bool, as_tensor, safe_div, to_float, wrap_angle

# WOMD challenge: measurement times and (lateral, longitudinal) miss thresholds in metres.
WAYMO_MEASURE_SECONDS = (3.0, 5.0, 8.0)
WAYMO_MISS_THRESHOLDS = {3.0: (1.0, 2.0), 5.0: (1.8, 3.6), 8.0: (3.0, 6.0)}
WAYMO_SPEED_BOUNDS = (1.4, 11.0)
WAYMO_SPEED_SCALES = (0.5, 1.0)
WAYMO_MAX_PREDICTIONS = 6

# ClassifyTrack buckets (motion_metrics_utils.cc after 62b97ad, 2024-03-18).
TRAJECTORY_TYPES = (
    "STATIONARY",
    "STRAIGHT",
    "STRAIGHT_LEFT",
    "STRAIGHT_RIGHT",
    "LEFT_U_TURN",
    "LEFT_TURN",
    "RIGHT_U_TURN",
    "RIGHT_TURN",
)
_STATIONARY, _STRAIGHT, _STRAIGHT_LEFT, _STRAIGHT_RIGHT, _LEFT_U, _LEFT, _RIGHT_U, _RIGHT = range(8)


# ---------------------------------------------------------------------------------------------
# Core tensor helpers
# ---------------------------------------------------------------------------------------------


def _distances(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """``pred (..., A, M, T, 2)``, ``gt (..., A, T, 2)`` -> L2 ``(..., A, M, T)``."""
    return torch.linalg.vector_norm(pred - gt.unsqueeze(-3), dim=-1)


def per_mode_ade(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor):
    """-> (ADE ``(..., A, M)`` over valid steps, agent has a valid step ``(..., A)``)."""
    d = _distances(pred, gt)
    v = valid.unsqueeze(-2).to(d.dtype)
    n = valid.sum(-1)
    ade = (d * v).sum(-1) / n.clamp_min(1).unsqueeze(-1).to(d.dtype)
    return ade, n > 0


def final_index(valid: torch.Tensor, final_step: str = "last_valid") -> tuple[torch.Tensor, torch.Tensor]:
    """Index of the step FDE is measured at, and whether it exists. ``valid (..., T)``.

    ``"last_valid"``: each agent's last valid step; ``"last"``: step ``T-1`` if valid."""
    t = valid.shape[-1]
    if final_step == "last":
        return torch.full(valid.shape[:-1], t - 1, dtype=torch.int64, device=valid.device), valid[..., -1]
    if final_step != "last_valid":
        raise ValueError(f"final_step must be 'last_valid' or 'last', got {final_step!r}")
    steps = torch.arange(t, device=valid.device)
    idx = torch.where(valid, steps, torch.full_like(steps, -1)).amax(-1)
    return idx.clamp_min(0), idx >= 0


def per_mode_fde(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, final_step: str = "last_valid"):
    """-> (FDE ``(..., A, M)``, agent measurable ``(..., A)``)."""
    d = _distances(pred, gt)  # (..., A, M, T)
    idx, ok = final_index(valid, final_step)
    idx = idx.unsqueeze(-1).unsqueeze(-1).expand(*d.shape[:-1], 1)
    return torch.gather(d, -1, idx).squeeze(-1), ok


def _prep(pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None):
    p = as_tensor(pred)
    g = as_tensor(gt)[..., :2]
    v = torch.ones(g.shape[:-1], dtype=torch.bool) if valid is None else as_bool(valid)
    return p[..., :2], g, v


def _marginal(err: torch.Tensor, ok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """per-agent-per-mode error -> (sum over measurable agents of min_m, count)."""
    best = err.amin(-1)
    return torch.where(ok, best, torch.zeros_like(best)).sum(), ok.sum()


def _joint(err: torch.Tensor, ok: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``err (..., A, M)``, ``ok (..., A)`` -> per scene min over modes of the agent mean
    ``(...)`` and whether the scene is measurable ``(...)``."""
    w = ok.unsqueeze(-1).to(err.dtype)
    n = ok.sum(-1)
    mean = (err * w).sum(-2) / n.clamp_min(1).unsqueeze(-1).to(err.dtype)  # (..., M)
    return mean.amin(-1), n > 0


# ---------------------------------------------------------------------------------------------
# Functional forms
# ---------------------------------------------------------------------------------------------


def min_ade(pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None) -> float:
    """Marginal minADE: ``mean_a min_m mean_{t valid} ||pred[a,m,t] - gt[a,t]||``.

    Args:
        pred: ``(A, M, T, 2)``; gt: ``(A, T, 2)`` (extra columns ignored); valid: ``(A, T)``.
    Returns:
        The mean over agents with at least one valid step; NaN if there is none.
    """
    p, g, v = _prep(pred, gt, valid)
    s, n = _marginal(*per_mode_ade(p, g, v))
    return to_float(safe_div(s, n))


def min_fde(pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None, final_step: str = "last_valid") -> float:
    """Marginal minFDE: per agent the best mode's error at its last valid step, mean over agents
    with a valid step (NaN if none). ``final_step="last"``: at step ``T-1`` only (WOMD/ViP3D)."""
    p, g, v = _prep(pred, gt, valid)
    s, n = _marginal(*per_mode_fde(p, g, v, final_step))
    return to_float(safe_div(s, n))


def joint_ade(pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None) -> float:
    """JADE / joint minADE: ``min_m mean_a ADE[a, m]`` (one mode index shared by all agents).
    Same arguments as :func:`min_ade`; agents without a valid step are left out; NaN if none."""
    p, g, v = _prep(pred, gt, valid)
    val, ok = _joint(*per_mode_ade(p, g, v))
    return to_float(val) if bool(ok) else math.nan


def joint_fde(pred: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None, final_step: str = "last_valid") -> float:
    """JFDE / joint minFDE: ``min_m mean_a FDE[a, m]`` (shared mode index)."""
    p, g, v = _prep(pred, gt, valid)
    val, ok = _joint(*per_mode_fde(p, g, v, final_step))
    return to_float(val) if bool(ok) else math.nan


def top_mode_ade_fde(
    pred: ArrayLike, scores: ArrayLike, gt: ArrayLike, valid: ArrayLike | None = None, convention: str = "masked"
) -> tuple[float, float]:
    """ADE/FDE of each agent's top-scored mode, averaged over agents (GameFormer/DIPP
    ``check_agent_prediction``; they keep only neighbours valid at the first future step).

    Args:
        pred ``(A, M, T, 2)``, scores ``(A, M)``, gt ``(A, T, 2)``, valid ``(A, T)``.
        convention: ``"masked"`` (mean over valid steps, FDE at the last valid step, agents
            without a valid step left out) or ``"gameformer"`` (agents valid at step 0;
            ``np.mean`` over all T steps with invalid ones as 0; FDE = step T-1, 0 if invalid).
    """
    p, g, v = _prep(pred, gt, valid)
    top = as_tensor(scores).argmax(-1)
    sel = torch.gather(p, 1, top.view(-1, 1, 1, 1).expand(-1, 1, *p.shape[2:]))  # (A,1,T,2)
    d = _distances(sel, g)[:, 0]  # (A, T)
    if convention == "gameformer":
        keep = v[:, 0]
        ade = (d * v).mean(-1)
        fde = d[:, -1] * v[:, -1]
    elif convention == "masked":
        keep = v.any(-1)
        ade = (d * v).sum(-1) / v.sum(-1).clamp_min(1)
        idx, _ = final_index(v)
        fde = torch.gather(d, 1, idx.unsqueeze(1))[:, 0]
    else:
        raise ValueError(f"unknown convention {convention!r}")
    n = keep.sum()
    return (to_float(safe_div((ade * keep).sum(), n)), to_float(safe_div((fde * keep).sum(), n)))


# ---------------------------------------------------------------------------------------------
# WOMD motion challenge
# ---------------------------------------------------------------------------------------------


def waymo_speed_scale(speed: torch.Tensor) -> torch.Tensor:
    """Threshold scale from the current speed: 0.5 below 1.4 m/s, 1.0 above 11 m/s, linear
    between (``motion_metrics.cc``)."""
    lo, hi = WAYMO_SPEED_BOUNDS
    s_lo, s_hi = WAYMO_SPEED_SCALES
    frac = ((speed - lo) / (hi - lo)).clamp(0.0, 1.0)
    return s_lo + (s_hi - s_lo) * frac


def waymo_is_match(
    pred_xy: torch.Tensor,
    gt_xy: torch.Tensor,
    gt_heading: torch.Tensor,
    speed: torch.Tensor,
    lateral_threshold: float,
    longitudinal_threshold: float,
) -> torch.Tensor:
    """WOMD ``IsMatch``: displacement rotated into the GT heading, ``|lat| <= s*thr_lat`` and
    ``|lon| <= s*thr_lon`` with ``s`` = :func:`waymo_speed_scale` of ``speed``. All args
    broadcast (positions with a trailing 2)."""
    d = pred_xy - gt_xy
    c, s = torch.cos(gt_heading), torch.sin(gt_heading)
    lon = d[..., 0] * c + d[..., 1] * s
    lat = -d[..., 0] * s + d[..., 1] * c
    scale = waymo_speed_scale(speed)
    return (lat.abs() <= scale * lateral_threshold) & (lon.abs() <= scale * longitudinal_threshold)


def classify_trajectory(
    start_xy: torch.Tensor,
    start_heading: torch.Tensor,
    start_vel: torch.Tensor,
    end_xy: torch.Tensor,
    end_heading: torch.Tensor,
    end_vel: torch.Tensor,
    merge_right_u_turn: bool = True,
) -> torch.Tensor:
    """WOMD ``ClassifyTrack`` (2024 thresholds), vectorised: start = current state, end = last
    valid future state. Returns indices into :data:`TRAJECTORY_TYPES` (right U-turn mapped to
    right turn when ``merge_right_u_turn``, as the mAP does)."""
    delta = end_xy - start_xy
    disp = torch.linalg.vector_norm(delta, dim=-1)
    dh = wrap_angle(end_heading - start_heading)
    c, s = torch.cos(start_heading), torch.sin(start_heading)
    dx = delta[..., 0] * c + delta[..., 1] * s
    dy = -delta[..., 0] * s + delta[..., 1] * c
    max_speed = torch.maximum(torch.linalg.vector_norm(start_vel, dim=-1), torch.linalg.vector_norm(end_vel, dim=-1))
    right_u = _RIGHT if merge_right_u_turn else _RIGHT_U
    out = torch.full(disp.shape, _LEFT, dtype=torch.int64, device=disp.device)
    out = torch.where(dx < 0.0, torch.full_like(out, _LEFT_U), out)
    out = torch.where(dy < 0, torch.where(dx < 0.0, torch.full_like(out, right_u), torch.full_like(out, _RIGHT)), out)
    straight = dh.abs() < math.pi / 6
    straight_type = torch.where(
        dy.abs() < 2.5,
        torch.full_like(out, _STRAIGHT),
        torch.where(dy < 0, torch.full_like(out, _STRAIGHT_RIGHT), torch.full_like(out, _STRAIGHT_LEFT)),
    )
    out = torch.where(straight, straight_type, out)
    return torch.where((max_speed < 2.0) & (disp < 3.0), torch.full_like(out, _STATIONARY), out)


def average_precision(scores: torch.Tensor, is_tp: torch.Tensor, num_gt: int) -> float:
    """WOMD AP: samples sorted by confidence (descending; false positives first on ties),
    precision made monotone, area under the "all points" PR curve. NaN when ``num_gt == 0``."""
    if num_gt == 0:
        return math.nan
    if scores.numel() == 0:
        return 0.0
    # lexsort: by score desc, then FP (0) before TP (1)
    order = torch.argsort(is_tp.to(torch.float64), stable=True)
    order = order[torch.argsort(-scores[order].to(torch.float64), stable=True)]
    tp = is_tp[order].to(torch.float64)
    ctp = tp.cumsum(0)
    precision = ctp / torch.arange(1, len(tp) + 1, dtype=torch.float64)
    recall = ctp / num_gt
    precision = precision.flip(0).cummax(0).values.flip(0)
    prev = torch.cat([torch.zeros(1, dtype=torch.float64), recall[:-1]])
    return float(((recall - prev) * precision).sum())


def waymo_motion_step_stats(
    pred: torch.Tensor,
    scores: torch.Tensor,
    gt_xy: torch.Tensor,
    gt_heading: torch.Tensor,
    gt_valid: torch.Tensor,
    current_speed: torch.Tensor,
    step: int,
    lateral_threshold: float,
    longitudinal_threshold: float,
    max_predictions: int = WAYMO_MAX_PREDICTIONS,
) -> dict[str, torch.Tensor]:
    """Per-prediction WOMD statistics at one measurement step.

    Args (``N`` joint predictions of ``A`` agents each; ``A = 1`` for marginal prediction):
        pred: ``(N, M, A, T, 2)``; scores: ``(N, M)``;
        gt_xy ``(N, A, T, 2)``, gt_heading ``(N, A, T)``, gt_valid ``(N, A, T)`` on the
        prediction's time steps; current_speed ``(N, A)``; step: index in ``T``.
    Returns (``(N,)`` each): ``ade`` / ``ade_ok``, ``fde`` / ``fde_ok``, ``miss`` (valid where
        ``fde_ok``), and for mAP ``mode_scores (N, M')``, ``mode_tp (N, M')``, ``mode_tp_soft``
        (later matches dropped: False and excluded via ``mode_keep_soft``).
    """
    m_keep = min(max_predictions, pred.shape[1])
    norm = scores / scores.sum(-1, keepdim=True).where(
        scores.sum(-1, keepdim=True) != 0, torch.ones_like(scores[:, :1])
    )
    norm = torch.where(scores.sum(-1, keepdim=True) == 0, torch.full_like(scores, 1.0 / scores.shape[1]), norm)
    order = torch.argsort(-norm, dim=-1, stable=True)[:, :m_keep]
    sc = torch.gather(norm, 1, order)
    pr = torch.gather(pred, 1, order.view(*order.shape, 1, 1, 1).expand(-1, -1, *pred.shape[2:]))
    # (N, A, M, T) distances
    d = _distances(pr.transpose(1, 2), gt_xy)
    upto = gt_valid[..., : step + 1]
    n_upto = upto.sum(-1)  # (N, A)
    ade_nam = (d[..., : step + 1] * upto.unsqueeze(-2)).sum(-1) / n_upto.clamp_min(1).unsqueeze(-1)
    ade_ok = (n_upto > 0).all(-1)
    ade = ade_nam.mean(1).amin(-1)
    valid_s = gt_valid[..., step].all(-1)  # (N,)
    fde = d[..., step].mean(1).amin(-1)
    match_am = waymo_is_match(
        pr[..., step, :].transpose(1, 2),
        gt_xy[..., step, :].unsqueeze(-2),
        gt_heading[..., step].unsqueeze(-1),
        current_speed.unsqueeze(-1),
        lateral_threshold,
        longitudinal_threshold,
    )  # (N, A, M)
    match = match_am.all(1)  # (N, M): every agent of the joint prediction matches
    miss = ~match.any(-1)
    first = match & (match.cumsum(-1) == 1)
    return {
        "ade": ade,
        "ade_ok": ade_ok,
        "fde": fde,
        "fde_ok": valid_s,
        "miss": miss,
        "mode_scores": sc,
        "mode_tp": first,
        "mode_keep_soft": ~match | first,
    }


def waymo_motion_metrics(
    pred: ArrayLike,
    scores: ArrayLike,
    gt_xy: ArrayLike,
    gt_heading: ArrayLike,
    gt_valid: ArrayLike,
    current_speed: ArrayLike,
    trajectory_type: ArrayLike | None,
    measure_steps: Sequence[int],
    thresholds: Sequence[tuple[float, float]] = tuple(WAYMO_MISS_THRESHOLDS.values()),
    max_predictions: int = WAYMO_MAX_PREDICTIONS,
) -> dict[str, list[float]]:
    """WOMD minADE / minFDE / miss rate / mAP / soft mAP at each measurement step, on one set of
    predictions treated as the whole dataset. Arguments as in :func:`waymo_motion_step_stats`;
    ``trajectory_type (N,)`` from :func:`classify_trajectory` (None: no mAP); ``thresholds``
    (lateral, longitudinal) per measurement step. Challenge at 2 Hz: ``measure_steps=(5, 9, 15)``.
    Returns ``{metric: [value per step]}`` (NaN where nothing was measurable)."""
    metric = WaymoMotionMetrics(measure_steps, thresholds, max_predictions)
    metric.update(
        as_tensor(pred),
        as_tensor(scores),
        as_tensor(gt_xy),
        as_tensor(gt_heading),
        as_bool(gt_valid),
        as_tensor(current_speed),
        None if trajectory_type is None else as_tensor(trajectory_type, torch.int64),
    )
    return {k: [to_float(x) for x in v.reshape(-1)] for k, v in metric.compute().items()}


def box_corners(box: torch.Tensor) -> torch.Tensor:
    """``(..., 5)`` [x, y, heading, length, width] -> corners ``(..., 4, 2)``."""
    c, s = torch.cos(box[..., 2]), torch.sin(box[..., 2])
    hl, hw = box[..., 3] / 2, box[..., 4] / 2
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=box.dtype, device=box.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=box.dtype, device=box.device)
    lx = sx * hl.unsqueeze(-1)
    ly = sy * hw.unsqueeze(-1)
    x = box[..., :1] + lx * c.unsqueeze(-1) - ly * s.unsqueeze(-1)
    y = box[..., 1:2] + lx * s.unsqueeze(-1) + ly * c.unsqueeze(-1)
    return torch.stack([x, y], -1)


def boxes_overlap(box_a: torch.Tensor, box_b: torch.Tensor) -> torch.Tensor:
    """Positive-area intersection of oriented boxes (separating-axis test, strict), broadcast
    over ``(..., 5)`` [x, y, heading, length, width]. Touching boxes do not overlap."""
    ca, cb = box_corners(box_a), box_corners(box_b)
    ca, cb = torch.broadcast_tensors(ca, cb)
    axes = []
    for box in (box_a, box_b):
        h = box[..., 2]
        axes += [torch.stack([torch.cos(h), torch.sin(h)], -1), torch.stack([-torch.sin(h), torch.cos(h)], -1)]
    sep = torch.zeros(ca.shape[:-2], dtype=torch.bool, device=ca.device)
    for ax in axes:
        ax = ax.unsqueeze(-2)
        pa = (ca * ax).sum(-1)
        pb = (cb * ax).sum(-1)
        sep = sep | (pa.amax(-1) <= pb.amin(-1) + 1e-9) | (pb.amax(-1) <= pa.amin(-1) + 1e-9)
    return ~sep


def heading_from_positions(xy: torch.Tensor) -> torch.Tensor:
    """WOMD ``PredictionToPolygon`` heading ``(..., T, 2) -> (..., T)``: first/last step from one
    segment, other steps the average angle of the two adjacent segments."""
    seg = xy[..., 1:, :] - xy[..., :-1, :]
    ang = torch.atan2(seg[..., 1], seg[..., 0])  # (..., T-1)
    first, last = ang[..., :1], ang[..., -1:]
    a, b = ang[..., 1:], ang[..., :-1]
    mid = torch.atan2(torch.sin(a) + torch.sin(b), torch.cos(a) + torch.cos(b))
    return torch.cat([first, mid, last], -1)


def overlap_flags(
    top_xy: ArrayLike, size: ArrayLike, other_boxes: ArrayLike, other_valid: ArrayLike, step: int
) -> torch.Tensor:
    """WOMD overlap of the highest-confidence mode up to (and including) ``step``.

    Args:
        top_xy: ``(N, T, 2)`` predicted centres of the top mode.
        size: ``(N, T, 2)`` [length, width] from the GT at each step.
        other_boxes: ``(N, O, T, 5)`` GT boxes of the other objects.
        other_valid: ``(N, O, T)`` valid at that step *and* at the current time.
    Returns ``(N,)`` bool: any positive-area overlap at any step ``<= step``.
    """
    xy = as_tensor(top_xy)
    heading = heading_from_positions(xy)
    box = torch.cat([xy, heading.unsqueeze(-1), as_tensor(size)], -1)[:, : step + 1]  # (N,T,5)
    ob = as_tensor(other_boxes)[:, :, : step + 1]
    hit = boxes_overlap(box.unsqueeze(1), ob) & as_bool(other_valid)[:, :, : step + 1]
    return hit.flatten(1).any(-1)


# ---------------------------------------------------------------------------------------------
# torchmetrics classes
# ---------------------------------------------------------------------------------------------


class _SumCount(Metric):
    full_state_update = False
    higher_is_better = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("total", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def _add(self, total: torch.Tensor, count: torch.Tensor) -> None:
        self.total += total.to(self.total)
        self.count += count.to(self.count)

    def compute(self) -> torch.Tensor:
        return safe_div(self.total, self.count)


class MinADE(_SumCount):
    """Marginal minADE over all agents of all updates. ``update(pred (B, A, M, T, 2),
    gt (B, A, T, 2), valid (B, A, T), agent_mask (B, A) optional)``."""

    def update(self, pred, gt, valid, agent_mask=None) -> None:
        p, g, v = _prep(pred, gt, valid)
        if agent_mask is not None:
            v = v & as_bool(agent_mask).unsqueeze(-1)
        self._add(*_marginal(*per_mode_ade(p, g, v)))


class MinFDE(_SumCount):
    """Marginal minFDE (see :func:`min_fde`), same update arguments as :class:`MinADE`."""

    def __init__(self, final_step: str = "last_valid", **kwargs):
        super().__init__(**kwargs)
        self.final_step = final_step

    def update(self, pred, gt, valid, agent_mask=None) -> None:
        p, g, v = _prep(pred, gt, valid)
        if agent_mask is not None:
            v = v & as_bool(agent_mask).unsqueeze(-1)
        self._add(*_marginal(*per_mode_fde(p, g, v, self.final_step)))


class JointADE(_SumCount):
    """JADE averaged over scenes (each update row ``B`` is one scene)."""

    def update(self, pred, gt, valid, agent_mask=None) -> None:
        p, g, v = _prep(pred, gt, valid)
        if agent_mask is not None:
            v = v & as_bool(agent_mask).unsqueeze(-1)
        val, ok = _joint(*per_mode_ade(p, g, v))
        self._add(torch.where(ok, val, torch.zeros_like(val)).sum(), ok.sum())


class JointFDE(_SumCount):
    """JFDE averaged over scenes (see :func:`joint_fde`)."""

    def __init__(self, final_step: str = "last_valid", **kwargs):
        super().__init__(**kwargs)
        self.final_step = final_step

    def update(self, pred, gt, valid, agent_mask=None) -> None:
        p, g, v = _prep(pred, gt, valid)
        if agent_mask is not None:
            v = v & as_bool(agent_mask).unsqueeze(-1)
        val, ok = _joint(*per_mode_fde(p, g, v, self.final_step))
        self._add(torch.where(ok, val, torch.zeros_like(val)).sum(), ok.sum())


class WaymoMotionMetrics(Metric):
    """WOMD minADE / minFDE / MR / mAP / soft mAP per measurement step, accumulated over the
    dataset (mAP samples are kept with ``dist_reduce_fx="cat"`` so DDP gathers them).

    ``update(pred (N, M, A, T, 2), scores (N, M), gt_xy (N, A, T, 2), gt_heading (N, A, T),
    gt_valid (N, A, T), current_speed (N, A), trajectory_type (N,) or None)``. For joint
    predictions the bucket is the first agent's trajectory type **[unverified against
    motion_metrics.cc, which was not available]**.
    """

    full_state_update = False

    def __init__(
        self,
        measure_steps: Sequence[int],
        thresholds: Sequence[tuple[float, float]] = tuple(WAYMO_MISS_THRESHOLDS.values()),
        max_predictions: int = WAYMO_MAX_PREDICTIONS,
        **kwargs,
    ):
        super().__init__(**kwargs)
        if len(measure_steps) != len(thresholds):
            raise ValueError("one (lateral, longitudinal) threshold pair per measurement step")
        self.measure_steps = tuple(int(s) for s in measure_steps)
        self.thresholds = tuple(thresholds)
        self.max_predictions = max_predictions
        k = len(self.measure_steps)
        for name in ("ade_sum", "ade_count", "fde_sum", "fde_count", "miss_sum"):
            self.add_state(name, torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("num_gt", torch.zeros(k, len(TRAJECTORY_TYPES), dtype=torch.float64), dist_reduce_fx="sum")
        for name in ("sample_score", "sample_tp", "sample_keep_soft", "sample_type", "sample_step"):
            self.add_state(name, [], dist_reduce_fx="cat")

    def update(self, pred, scores, gt_xy, gt_heading, gt_valid, current_speed, trajectory_type=None) -> None:
        pred, scores, gt_xy = as_tensor(pred), as_tensor(scores), as_tensor(gt_xy)
        gt_heading, gt_valid, speed = as_tensor(gt_heading), as_bool(gt_valid), as_tensor(current_speed)
        for i, (step, (lat, lon)) in enumerate(zip(self.measure_steps, self.thresholds)):
            st = waymo_motion_step_stats(
                pred, scores, gt_xy, gt_heading, gt_valid, speed, step, lat, lon, self.max_predictions
            )
            self.ade_sum[i] += st["ade"][st["ade_ok"]].sum()
            self.ade_count[i] += st["ade_ok"].sum()
            ok = st["fde_ok"]
            self.fde_sum[i] += st["fde"][ok].sum()
            self.fde_count[i] += ok.sum()
            self.miss_sum[i] += st["miss"][ok].sum()
            if trajectory_type is not None:
                tt = as_tensor(trajectory_type, torch.int64)
                tt = tt.reshape(-1)
                self.num_gt[i] += torch.bincount(tt[ok], minlength=len(TRAJECTORY_TYPES)).to(self.num_gt)
                m = st["mode_scores"].shape[1]
                self.sample_score.append(st["mode_scores"][ok].reshape(-1).to(torch.float64))
                self.sample_tp.append(st["mode_tp"][ok].reshape(-1).to(torch.float64))
                self.sample_keep_soft.append(st["mode_keep_soft"][ok].reshape(-1).to(torch.float64))
                self.sample_type.append(tt[ok].repeat_interleave(m).to(torch.float64))
                self.sample_step.append(torch.full((int(ok.sum()) * m,), float(i), dtype=torch.float64))

    def compute(self) -> dict[str, torch.Tensor]:
        out = {
            "minADE": safe_div(self.ade_sum, self.ade_count),
            "minFDE": safe_div(self.fde_sum, self.fde_count),
            "miss_rate": safe_div(self.miss_sum, self.fde_count),
        }
        if self.num_gt.sum() > 0:
            cat = lambda x: torch.cat(x) if isinstance(x, list) else x  # noqa: E731
            score, tp = cat(self.sample_score), cat(self.sample_tp) > 0.5
            keep, typ, stp = cat(self.sample_keep_soft) > 0.5, cat(self.sample_type), cat(self.sample_step)
            maps, soft = [], []
            for i in range(len(self.measure_steps)):
                aps, saps = [], []
                for b in range(len(TRAJECTORY_TYPES)):
                    n = int(self.num_gt[i, b])
                    if n == 0:
                        continue
                    sel = (stp == i) & (typ == b)
                    aps.append(average_precision(score[sel], tp[sel], n))
                    sel = sel & keep
                    saps.append(average_precision(score[sel], tp[sel], n))
                maps.append(sum(aps) / len(aps) if aps else math.nan)
                soft.append(sum(saps) / len(saps) if saps else math.nan)
            out["mAP"] = torch.tensor(maps, dtype=torch.float64)
            out["soft_mAP"] = torch.tensor(soft, dtype=torch.float64)
        return out


class OverlapRate(_SumCount):
    """WOMD overlap rate at one step; ``update`` takes :func:`overlap_flags`' arguments."""

    def __init__(self, step: int, **kwargs):
        super().__init__(**kwargs)
        self.step = step

    def update(self, top_xy, size, other_boxes, other_valid, measured=None) -> None:
        hit = overlap_flags(top_xy, size, other_boxes, other_valid, self.step)
        ok = torch.ones_like(hit) if measured is None else as_bool(measured)
        self._add(hit[ok].sum(), ok.sum())

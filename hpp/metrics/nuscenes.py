"""nuScenes metrics: UniAD/VAD planning, FIERY occupancy IoU/VPQ, ViP3D motion (spec §3).

Planning (UniAD ``planning_metrics.py``, VAD ``metric_stp3.py``):

* Per-step L2 ``sqrt(sum_xy (pred-gt)^2 * mask)`` summed over samples and divided by the number
  of samples (masked steps contribute 0 but stay in the denominator, as in UniAD).
* Box collision: the ego box (W = 1.85 m, L = 4.084 m, centre shifted +0.5 m forward) is
  **axis-aligned** (ego yaw ignored) and translated to each plan point; it collides when any
  occupied GT cell lies inside it. ``obj_col`` (centre cell only) is also returned. Steps where
  the *GT trajectory's own* box collides are removed from the numerator but stay in the
  denominator (UniAD#231: dropping this mask raises the rate a lot).
* Conventions (each table must say which):
  ``"uniad"`` (UniAD paper default, HPP's tables): the value **at** the horizon step
  (L2@1/2/3 s = per-step value at index 1/3/5 at 2 Hz);
  ``"stp3"`` (ST-P3 / VAD, UniAD PR #173): the **mean of the per-step values up to** the
  horizon. UniAD reports 0.51/0.98/1.65 (uniad) vs 0.42/0.64/0.91 (stp3) for the same model.
  VAD additionally draws occupancy from GT boxes with agent yaw and includes pedestrians; that is
  an input choice, not reproduced here.
* Grid: we rasterise in the :mod:`hpp.config` grid (x forward, y left). UniAD's LiDAR-frame
  grid (x negated, ``bx = -49.75``) differs by an axis permutation; cell-centre-inside-box
  sampling here replaces ``skimage.draw.polygon``, so single boundary cells may differ.

Occupancy (FIERY ``metrics.py``, byte-identical in UniAD): IoU with TP/FP/FN summed over all
pixels, frames and samples; VPQ with IoU > 0.5 matching (the code's IoU is
``(inter + 1e-9) / (union + 1e-9)``, so an IoU of exactly 0.5 matches), temporal consistency (a GT instance
matched to a different predicted id than before counts as FN + FP and the mapping is updated),
FP = unmatched predicted instances with non-zero area in the crop, global sums and
``PQ = iou_sum / max(TP + FP/2 + FN/2, 1)``. Ranges: near 30 x 30 m, far 100 x 100 m
(the full 200 x 200 grid at 0.5 m; **not** 50 x 50).

Motion (ViP3D ``tools/prediction_eval.py``): Hungarian matching of predictions to GT agents on
current-centre distance (<= 2 m); minADE over valid steps (argmin by ADE), minFDE at the last
step if valid, MR = minFDE > 2 m, ``EPA = max(0, (hits - 0.5 * unmatched predictions) / GT agents
valid at the last step)`` with hits = matched agents that do not miss. **UniAD's variant**
(``nuscenes_eval_motion.py``) differs: greedy matching by detection score, class merge
(car/pedestrian), MR = min over modes of max over valid steps of L2 > 2 m, the per-match
errors go through nuScenes ``calc_tp`` (interpolated over recall), and
``EPA = (N_tp - 0.5 N_det_fp) / N_gt`` without clipping; not implemented here.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torchmetrics import Metric

from hpp.metrics._common import ArrayLike, as_bool, as_tensor, safe_div, to_float

UNIAD_EGO_LENGTH = 4.084
UNIAD_EGO_WIDTH = 1.85
UNIAD_EGO_OFFSET = 0.5
#: FIERY/UniAD evaluation ranges in metres (square side).
NEAR_RANGE_M = 30.0
FAR_RANGE_M = 100.0


def _ego_box_offsets(grid: dict, length: float, width: float, offset: float, device=None) -> torch.Tensor:
    """Cell offsets ``(P, 2)`` [d_row, d_col] of the axis-aligned ego box relative to the ego's
    cell (cell centres inside the box)."""
    ppm = grid["pixels_per_meter"]
    half_r = int(math.ceil((length / 2 + abs(offset)) * ppm)) + 1
    half_c = int(math.ceil(width / 2 * ppm)) + 1
    dr = torch.arange(-half_r, half_r + 1, device=device)
    dc = torch.arange(-half_c, half_c + 1, device=device)
    rr, cc = torch.meshgrid(dr, dc, indexing="ij")
    x = -rr.to(torch.float64) / ppm  # row = ego_row - x*ppm
    y = -cc.to(torch.float64) / ppm
    inside = ((x - offset).abs() <= length / 2) & (y.abs() <= width / 2)
    return torch.stack([rr[inside], cc[inside]], -1)


def box_collision_steps(
    traj_xy: torch.Tensor,
    occupancy: torch.Tensor,
    grid: dict,
    length: float = UNIAD_EGO_LENGTH,
    width: float = UNIAD_EGO_WIDTH,
    offset: float = UNIAD_EGO_OFFSET,
) -> tuple[torch.Tensor, torch.Tensor]:
    """UniAD ``evaluate_single_coll`` on our grid, batched.

    Args:
        traj_xy: ``(B, T, 2)`` ego-frame positions; occupancy: ``(B, T, H, W)`` GT occupancy.
    Returns:
        (box collision ``(B, T)``, centre-cell collision ``(B, T)``). Box cells outside the grid
        are ignored; the centre is clipped to the grid as UniAD does.
    """
    b, t, h, w = occupancy.shape
    ppm = grid["pixels_per_meter"]
    occ = as_bool(occupancy)
    row = grid["ego_row"] - torch.round(traj_xy[..., 0] * ppm).to(torch.int64)  # (B, T)
    col = grid["ego_col"] - torch.round(traj_xy[..., 1] * ppm).to(torch.int64)
    off = _ego_box_offsets(grid, length, width, offset, occ.device)  # (P, 2)
    rr = row.unsqueeze(-1) + off[:, 0]
    cc = col.unsqueeze(-1) + off[:, 1]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    flat = occ.reshape(b, t, h * w)
    idx = rr.clamp(0, h - 1) * w + cc.clamp(0, w - 1)
    box = (torch.gather(flat, -1, idx) & inside).any(-1)
    cidx = row.clamp(0, h - 1) * w + col.clamp(0, w - 1)
    centre = torch.gather(flat, -1, cidx.unsqueeze(-1)).squeeze(-1)
    return box, centre


def _horizon_values(per_step: torch.Tensor, horizons: Sequence[int], convention: str) -> list[float]:
    """``per_step (T,)`` -> value per horizon index (0-based step) under ``convention``."""
    out = []
    for i in horizons:
        if convention == "uniad":
            out.append(to_float(per_step[i]))
        elif convention == "stp3":
            out.append(to_float(per_step[: i + 1].mean()))
        else:
            raise ValueError(f"convention must be 'uniad' or 'stp3', got {convention!r}")
    return out


class NuScenesPlanningMetric(Metric):
    """UniAD ``PlanningMetric``: per-step L2 and (box / centre) collision sums over samples.

    ``update(pred_xy (B, T, 2), gt_xy (B, T, 2), gt_mask (B, T), occupancy (B, T, H, W))``.
    ``compute()`` returns both conventions, labelled, at the ``horizons`` step indices (2 Hz:
    1/3/5 = 1/2/3 s): ``{"uniad": {"l2": [...], "obj_col": [...], "obj_box_col": [...]},
    "stp3": {...}, "per_step": {...}}``. Rates are fractions (UniAD prints x100).
    """

    full_state_update = False

    def __init__(self, grid: dict, num_steps: int = 6, horizons: Sequence[int] = (1, 3, 5), **kwargs):
        super().__init__(**kwargs)
        self.grid = dict(grid)
        self.horizons = tuple(horizons)
        for name in ("l2", "obj_col", "obj_box_col"):
            self.add_state(name, torch.zeros(num_steps, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("total", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_xy, gt_xy, gt_mask, occupancy) -> None:
        p, g, m = as_tensor(pred_xy)[..., :2], as_tensor(gt_xy)[..., :2], as_tensor(gt_mask)
        l2 = torch.sqrt((((p - g) ** 2) * m.unsqueeze(-1)).sum(-1))
        occ = as_bool(occupancy)
        box, centre = box_collision_steps(p, occ, self.grid)
        gt_box, gt_centre = box_collision_steps(g, occ, self.grid)
        self.l2 += l2.sum(0)
        # GT-collision masking: numerator only.
        self.obj_col += (centre & ~gt_centre).sum(0).to(self.obj_col)
        self.obj_box_col += (box & ~gt_box).sum(0).to(self.obj_box_col)
        self.total += float(p.shape[0])

    def compute(self) -> dict:
        tot = self.total.clamp_min(1)
        per_step = {name: getattr(self, name) / tot for name in ("l2", "obj_col", "obj_box_col")}
        out: dict = {"per_step": {k: v.tolist() for k, v in per_step.items()}}
        for conv in ("uniad", "stp3"):
            out[conv] = {k: _horizon_values(v, self.horizons, conv) for k, v in per_step.items()}
        return out


def nuscenes_planning(
    pred_xy: ArrayLike,
    gt_xy: ArrayLike,
    gt_mask: ArrayLike,
    occupancy: ArrayLike,
    grid: dict,
    convention: str = "uniad",
    horizons: Sequence[int] = (1, 3, 5),
) -> dict[str, list[float]]:
    """Functional :class:`NuScenesPlanningMetric` over one batch treated as the dataset, in one
    ``convention`` ("uniad" or "stp3")."""
    if convention not in ("uniad", "stp3"):
        raise ValueError(f"convention must be 'uniad' or 'stp3', got {convention!r}")
    p = as_tensor(pred_xy)
    metric = NuScenesPlanningMetric(grid, num_steps=p.shape[-2], horizons=horizons)
    metric.update(p, gt_xy, gt_mask, occupancy)
    return metric.compute()[convention]


# ---------------------------------------------------------------------------------------------
# Occupancy IoU and VPQ (FIERY)
# ---------------------------------------------------------------------------------------------


def crop_slices(grid: dict, range_m: float) -> tuple[slice, slice]:
    """Rows/cols of a ``range_m x range_m`` square centred on the ego cell (UniAD 200 x 200 at
    0.5 m: 30 m -> cells 70:130, 100 m -> 0:200)."""
    half = int(round(range_m / 2 * grid["pixels_per_meter"]))
    r0, c0 = grid["ego_row"] - half, grid["ego_col"] - half
    return (
        slice(max(r0, 0), min(r0 + 2 * half, grid["grid_height"])),
        slice(max(c0, 0), min(c0 + 2 * half, grid["grid_width"])),
    )


class OccupancyIoU(Metric):
    """FIERY ``IntersectionOverUnion`` for the vehicle class: ``TP / (TP + FP + FN)`` over all
    pixels, frames and samples. ``update(pred (…, H, W) bool, gt (…, H, W) bool)``."""

    full_state_update = False
    higher_is_better = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for n in ("tp", "fp", "fn"):
            self.add_state(n, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred, gt) -> None:
        p, g = as_bool(pred), as_bool(gt)
        self.tp += (p & g).sum().to(self.tp)
        self.fp += (p & ~g).sum().to(self.tp)
        self.fn += (~p & g).sum().to(self.tp)

    def compute(self) -> torch.Tensor:
        return safe_div(self.tp, self.tp + self.fp + self.fn)


def occupancy_iou(pred: ArrayLike, gt: ArrayLike) -> float:
    m = OccupancyIoU()
    m.update(pred, gt)
    return to_float(m.compute())


def _relabel(ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Instance ids ``(…)`` -> dense 0..K labels (0 = background) and the original id of each."""
    uniq, inv = torch.unique(ids, return_inverse=True)
    if uniq.numel() == 0 or uniq[0] != 0:
        uniq = torch.cat([uniq.new_zeros(1), uniq])
        inv = inv + 1
    return inv, uniq


class VPQ(Metric):
    """FIERY/UniAD ``PanopticMetric`` (temporally consistent), vehicle class only.

    ``update(pred_instance (B, T, H, W) int, gt_instance (B, T, H, W) int)`` with 0 = background;
    ids are per sample and must be consistent over its frames. ``compute()`` -> dict ``pq`` (the
    reported VPQ, a fraction), ``sq``, ``rq``. Frames are looped (a sample's id mapping carries
    over); matching inside a frame is vectorised. Matches are unique because IoU > 0.5.
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for n in ("iou", "tp", "fp", "fn"):
            self.add_state(n, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_instance, gt_instance) -> None:
        pred = as_tensor(pred_instance, torch.int64)
        gt = as_tensor(gt_instance, torch.int64)
        for b in range(gt.shape[0]):
            # Dense ids per sample so the mapping can be a tensor (gt dense id -> pred orig id).
            g_dense, g_ids = _relabel(gt[b])
            p_dense, p_ids = _relabel(pred[b])
            ng, np_ = len(g_ids), len(p_ids)
            mapping = torch.full((ng,), -1, dtype=torch.int64)
            for t in range(gt.shape[1]):
                gd, pd = g_dense[t].reshape(-1), p_dense[t].reshape(-1)
                conf = torch.bincount(gd * np_ + pd, minlength=ng * np_).reshape(ng, np_).to(torch.float64)
                area_g, area_p = conf.sum(1, keepdim=True), conf.sum(0, keepdim=True)
                union = area_g + area_p - conf
                iou = torch.where(union > 0, (conf + 1e-9) / (union + 1e-9), torch.zeros_like(conf))
                things = iou[1:, 1:]
                match = things > 0.5
                gi, pi = match.nonzero(as_tuple=True)
                gi, pi = gi + 1, pi + 1
                prev = mapping[gi]
                switched = (prev != -1) & (prev != pi)
                self.tp += (~switched).sum().to(self.tp)
                self.iou += iou[gi, pi][~switched].sum()
                self.fn += switched.sum().to(self.tp)
                self.fp += switched.sum().to(self.tp)
                mapping[gi] = pi
                g_present = area_g[1:, 0] > 0
                p_present = area_p[0, 1:] > 0
                self.fn += (g_present & ~match.any(1)).sum().to(self.tp)
                self.fp += (p_present & ~match.any(0)).sum().to(self.tp)

    def compute(self) -> dict[str, torch.Tensor]:
        den = torch.clamp_min(self.tp + self.fp / 2 + self.fn / 2, 1.0)
        return {"pq": self.iou / den, "sq": self.iou / self.tp.clamp_min(1.0), "rq": self.tp / den}


def vpq(pred_instance: ArrayLike, gt_instance: ArrayLike) -> float:
    """VPQ (FIERY code rules) of ``(B, T, H, W)`` instance maps; see :class:`VPQ`."""
    m = VPQ()
    m.update(pred_instance, gt_instance)
    return to_float(m.compute()["pq"])


# ---------------------------------------------------------------------------------------------
# Motion (ViP3D)
# ---------------------------------------------------------------------------------------------


class ViP3DMotion(Metric):
    """ViP3D ``prediction_eval.py`` minADE / minFDE / MR / EPA, accumulated over samples.

    ``update(pred_xy (P, M, T, 2), pred_centre (P, 2), gt_xy (G, T, 2), gt_valid (G, T),
    gt_centre (G, 2))`` for **one sample** (Hungarian matching per sample, a scipy call).
    Global sums; EPA is computed from the global counts **[unverified whether ViP3D averages per
    sample]**.
    """

    full_state_update = False

    def __init__(self, match_threshold: float = 2.0, miss_threshold: float = 2.0, fp_penalty: float = 0.5, **kwargs):
        super().__init__(**kwargs)
        self.match_threshold, self.miss_threshold, self.fp_penalty = match_threshold, miss_threshold, fp_penalty
        for n in ("ade_sum", "matched", "fde_sum", "fde_count", "miss_sum", "hits", "unmatched_pred", "gt_final"):
            self.add_state(n, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_xy, pred_centre, gt_xy, gt_valid, gt_centre) -> None:
        p, pc = as_tensor(pred_xy), as_tensor(pred_centre)
        g, v, gc = as_tensor(gt_xy)[..., :2], as_bool(gt_valid), as_tensor(gt_centre)
        self.gt_final += v[:, -1].sum().to(self.gt_final) if len(g) else 0.0
        if len(p) == 0 or len(g) == 0:
            self.unmatched_pred += float(len(p))
            return
        cost = torch.cdist(gc, pc).numpy()
        cost = np.where(cost > self.match_threshold, 1e4, cost)
        gi, pi = linear_sum_assignment(cost)
        keep = cost[gi, pi] <= self.match_threshold
        gi, pi = torch.as_tensor(gi[keep]), torch.as_tensor(pi[keep])
        self.unmatched_pred += float(len(p) - len(pi))
        if len(gi) == 0:
            return
        d = torch.linalg.vector_norm(p[pi] - g[gi].unsqueeze(1), dim=-1)  # (K, M, T)
        vv = v[gi]
        n = vv.sum(-1)
        ok = n > 0
        ade = (d * vv.unsqueeze(1)).sum(-1) / n.clamp_min(1).unsqueeze(-1)
        self.ade_sum += ade.amin(-1)[ok].sum()
        self.matched += ok.sum().to(self.matched)
        fin = vv[:, -1]
        fde = d[..., -1].amin(-1)
        self.fde_sum += fde[fin].sum()
        self.fde_count += fin.sum().to(self.matched)
        miss = fde > self.miss_threshold
        self.miss_sum += (miss & fin).sum().to(self.matched)
        self.hits += (~miss & fin).sum().to(self.matched)

    def compute(self) -> dict[str, torch.Tensor]:
        epa = (self.hits - self.fp_penalty * self.unmatched_pred) / self.gt_final
        return {
            "minADE": safe_div(self.ade_sum, self.matched),
            "minFDE": safe_div(self.fde_sum, self.fde_count),
            "miss_rate": safe_div(self.miss_sum, self.fde_count),
            "EPA": torch.where(self.gt_final > 0, epa.clamp_min(0.0), torch.tensor(math.nan, dtype=torch.float64)),
        }

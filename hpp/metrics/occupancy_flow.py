"""Waymo Occupancy & Flow challenge metrics (spec §1), in torch without TensorFlow.

Reference: ``waymo-open-dataset@99a4cb3:src/waymo_open_dataset/utils/occupancy_flow_metrics.py``
(``compute_occupancy_flow_metrics``, ``_compute_occupancy_auc``, ``_compute_occupancy_soft_iou``,
``_compute_flow_epe``, ``_flow_warp``), with the 2022-05 fixes (empty-waypoint skip, flow-grounded
AUC called as ``(true_all, pred_all * warped_origin)``).

Conventions kept on purpose (do not "simplify"):

* AUC is Keras' ``tf.keras.metrics.AUC(num_thresholds=100, curve='PR',
  summation_method='interpolation')``: the Davis-Goadrich interpolated PR area over the 100
  thresholds ``[-1e-7, 1/99, ..., 98/99, 1+1e-7]``. It is **not** sklearn's
  ``average_precision_score`` (step-wise, exact thresholds; differs by ~0.01), not torchmetrics'
  ``binary_average_precision(thresholds=100)`` (OFMPNet's port; differs by ~0.005) and not ROC-AUC
  (OPGP's ``metric.py`` uses ``torchmetrics.functional.auroc``: a different metric, do not compare).
* All cells of the given arrays are pooled; an empty ground truth gives AUC 0 and soft-IoU 0
  (``divide_no_nan``), which is why waypoints without ground truth are *skipped* by
  :func:`occupancy_flow_metrics` (``has_obs[k] = max(true_obs[k]) > 0`` etc.).
* EPE is averaged over the cells whose *true* flow is non-zero (stationary vehicles excluded), in
  grid cells.
* The flow warp is bilinear with zeros outside the grid (Waymo pads by one zero cell and samples
  with ``tensorflow_graphics`` ZERO border; the net effect is this). Flow channels are
  ``(d_col, d_row)`` = Waymo's ``(dx, dy)``; the sample point of cell (row, col) is
  ``(row + d_row, col + d_col)``.
* Aggregation: Waymo's function pools a whole batch (numbers then depend on the batch size). We
  compute every scenario on its own (batch = 1) and average over scenarios, the reference
  recipe of the spec (server-side aggregation is unpublished). A scenario with no waypoint that
  has ground truth scores 0 for that metric, as Waymo's ``_mean([])`` does; set
  ``count_empty_scenarios=False`` on :class:`OccupancyFlowMetrics` to leave such scenarios out.
"""

from __future__ import annotations

from typing import Optional

import torch
from torchmetrics import Metric

from hpp.metrics._common import ArrayLike, as_bool, as_tensor, divide_no_nan, safe_div, to_float

NUM_THRESHOLDS = 100


# ---------------------------------------------------------------------------------------------
# Keras interpolated PR-AUC
# ---------------------------------------------------------------------------------------------


def keras_pr_auc_bucket_counts(
    pred: torch.Tensor, true: torch.Tensor, num_thresholds: int = NUM_THRESHOLDS
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-threshold-bucket positive/negative counts, grouped over the leading axis.

    Args:
        pred: ``(G, N)`` predictions (clipped to [0, 1]; float32 as in Keras).
        true: ``(G, N)`` labels (any non-zero value is positive).
    Returns:
        tp_bucket, fp_bucket: ``(G, num_thresholds)`` float64 counts. Keras'
        ``_update_confusion_matrix_variables_optimized``: bucket = ``ceil(p*(T-1)) - 1`` clamped
        at 0 (the end thresholds carry an epsilon), so a cell falls in bucket i iff
        ``thresholds[i] < p <= thresholds[i+1]``.
    """
    g, n = pred.shape
    p32 = pred.to(torch.float32).clamp(0.0, 1.0)
    bucket = (torch.ceil(p32 * (num_thresholds - 1)) - 1).clamp_min(0).to(torch.int64)
    flat = bucket + torch.arange(g, device=pred.device).unsqueeze(1) * num_thresholds
    pos = as_bool(true).reshape(g, n)
    size = g * num_thresholds
    tp = torch.bincount(flat[pos], minlength=size).reshape(g, num_thresholds).to(torch.float64)
    fp = torch.bincount(flat[~pos], minlength=size).reshape(g, num_thresholds).to(torch.float64)
    return tp, fp


def keras_pr_auc_from_buckets(tp_bucket: torch.Tensor, fp_bucket: torch.Tensor) -> torch.Tensor:
    """Keras ``interpolate_pr_auc`` from bucket counts ``(..., T)`` -> ``(...)``.

    TP[i] / FP[i] (cells with ``p > thresholds[i]``) are reverse cumulative sums of the buckets.
    """
    tp = tp_bucket.flip(-1).cumsum(-1).flip(-1)
    fp = fp_bucket.flip(-1).cumsum(-1).flip(-1)
    total_pos = tp[..., :1]
    fn = total_pos - tp
    dtp = tp[..., :-1] - tp[..., 1:]
    p = tp + fp
    dp = p[..., :-1] - p[..., 1:]
    prec_slope = divide_no_nan(dtp, dp.clamp_min(0))
    intercept = tp[..., 1:] - prec_slope * p[..., 1:]
    both_pos = (p[..., :-1] > 0) & (p[..., 1:] > 0)
    ratio = torch.where(both_pos, divide_no_nan(p[..., :-1], p[..., 1:].clamp_min(0)), torch.ones_like(dp))
    # log(ratio) is finite where both_pos; elsewhere ratio = 1.
    increment = divide_no_nan(
        prec_slope * (dtp + intercept * torch.log(ratio)), (tp[..., 1:] + fn[..., 1:]).clamp_min(0)
    )
    return increment.sum(-1)


def _grouped_auc(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """``(G, N)`` -> ``(G,)`` Keras PR-AUC of each group."""
    return keras_pr_auc_from_buckets(*keras_pr_auc_bucket_counts(pred, true))


def _grouped_soft_iou(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """``(G, N)`` -> ``(G,)`` Waymo soft IoU ``I / (mean p + mean g - I)``, ``I = mean(p*g)``."""
    p = pred.to(torch.float64)
    g = true.to(torch.float64)
    inter = (p * g).mean(-1)
    union = p.mean(-1) + g.mean(-1) - inter
    return divide_no_nan(inter, union)


def occupancy_auc(pred: ArrayLike, true: ArrayLike) -> float:
    """Keras interpolated PR-AUC (100 thresholds) over all cells pooled.

    Args:
        pred: any shape, predicted occupancy in [0, 1] (clipped).
        true: same shape, binary ground truth (non-zero = occupied).
    Returns:
        The area; 0.0 for an all-empty ground truth (Keras' ``div_no_nan``).
    """
    p = as_tensor(pred, torch.float32).reshape(1, -1)
    t = as_bool(true).reshape(1, -1)
    return to_float(_grouped_auc(p, t)[0])


def soft_iou(pred: ArrayLike, true: ArrayLike) -> float:
    """Waymo soft IoU over all cells pooled: ``sum(p*g) / (sum(p) + sum(g) - sum(p*g))``;
    0.0 when both are empty."""
    p = as_tensor(pred).reshape(1, -1)
    t = as_tensor(true).reshape(1, -1)
    return to_float(_grouped_soft_iou(p, t)[0])


def _epe_sums(pred_flow: torch.Tensor, true_flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(..., 2)`` -> (sum of EPE over non-zero-true-flow cells, number of such cells),
    reduced over every axis but the first."""
    exists = (true_flow != 0).any(-1)
    epe = torch.linalg.vector_norm((true_flow - pred_flow) * exists.unsqueeze(-1), dim=-1)
    dims = tuple(range(1, epe.dim()))
    return epe.sum(dims), exists.to(torch.float64).sum(dims)


def flow_epe(pred_flow: ArrayLike, true_flow: ArrayLike) -> float:
    """Mean end-point error ``||f_true - f_pred||`` in grid cells over the cells whose true flow is
    non-zero; 0.0 when there is no such cell (Waymo's ``divide_no_nan``).

    Args:
        pred_flow, true_flow: ``(..., 2)`` flow fields (``(d_col, d_row)``).
    """
    p = as_tensor(pred_flow).reshape(1, -1, 2)
    t = as_tensor(true_flow).reshape(1, -1, 2)
    s, n = _epe_sums(p, t)
    return to_float(divide_no_nan(s, n)[0])


def flow_warp_torch(origin: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Batched :func:`flow_warp`: ``origin (..., H, W)``, ``flow (..., H, W, 2)`` -> ``(..., H, W)``.

    Exact bilinear sampling with zeros outside (equal to
    ``scipy.ndimage.map_coordinates(order=1, mode='grid-constant', cval=0)`` at
    ``(row + d_row, col + d_col)`` and to ``grid_sample(align_corners=True, padding_mode='zeros')``).
    """
    origin = origin.to(torch.float64)
    flow = flow.to(torch.float64)
    h, w = origin.shape[-2:]
    lead = origin.shape[:-2]
    rows = torch.arange(h, dtype=torch.float64, device=origin.device).view(h, 1)
    cols = torch.arange(w, dtype=torch.float64, device=origin.device).view(1, w)
    y = rows + flow[..., 1]
    x = cols + flow[..., 0]
    y0 = torch.floor(y)
    x0 = torch.floor(x)
    wy1 = y - y0
    wx1 = x - x0
    flat = origin.reshape(*lead, h * w)
    out = torch.zeros_like(y)
    for dy, wy in ((0, 1 - wy1), (1, wy1)):
        for dx, wx in ((0, 1 - wx1), (1, wx1)):
            yi = y0 + dy
            xi = x0 + dx
            inside = (yi >= 0) & (yi < h) & (xi >= 0) & (xi < w)
            idx = (yi.clamp(0, h - 1) * w + xi.clamp(0, w - 1)).to(torch.int64)
            val = torch.gather(flat, -1, idx.reshape(*lead, h * w)).reshape(y.shape)
            out = out + torch.where(inside, val, torch.zeros_like(val)) * wy * wx
    return out


def flow_warp(origin_occupancy: ArrayLike, flow: ArrayLike) -> torch.Tensor:
    """Warp ``origin_occupancy (H, W)`` by the backward ``flow (H, W, 2)`` (``(d_col, d_row)`` in
    cells): ``out[r, c] = bilinear(origin, r + d_row, c + d_col)``, zero outside. Returns
    ``(H, W)`` float64 (a tensor; ``.numpy()`` for numpy)."""
    return flow_warp_torch(as_tensor(origin_occupancy), as_tensor(flow))


# ---------------------------------------------------------------------------------------------
# Whole-scenario metrics
# ---------------------------------------------------------------------------------------------

#: The arrays of one occupancy-flow evaluation case, in :meth:`OccupancyFlowMetrics.update`'s
#: argument order (the reference harness, ``hpp.metrics.reference``, names its arrays the same).
CASE_ARRAYS = (
    "true_observed",
    "true_occluded",
    "true_flow",
    "flow_origin",
    "pred_observed",
    "pred_occluded",
    "pred_flow",
)

OCC_FLOW_KEYS = (
    "auc_observed",
    "auc_occluded",
    "soft_iou_observed",
    "soft_iou_occluded",
    "epe",
    "flow_grounded_auc",
    "flow_grounded_soft_iou",
)


def occupancy_flow_metrics_batched(
    true_observed: torch.Tensor,
    true_occluded: torch.Tensor,
    true_flow: torch.Tensor,
    flow_origin_occupancy: torch.Tensor,
    pred_observed: torch.Tensor,
    pred_occluded: Optional[torch.Tensor] = None,
    pred_flow: Optional[torch.Tensor] = None,
    per_waypoint: bool = False,
) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Per-scenario Waymo metrics for ``S`` scenarios at once.

    Args (``K`` waypoints):
        true_observed, true_occluded, flow_origin_occupancy: ``(S, K, H, W)``.
        true_flow: ``(S, K, H, W, 2)``.
        pred_observed: ``(S, K, H, W)`` in [0, 1]; pred_occluded likewise or None;
        pred_flow: ``(S, K, H, W, 2)`` or None.
    Returns:
        ``{key: (value (S,), num_waypoints_with_gt (S,))}`` where value is the mean over the
        waypoints that have ground truth (0 where none), for every key computable from the
        given predictions. With ``per_waypoint``: ``{key: (value (S, K), has_gt (S, K) bool)}``,
        each waypoint's own value (meaningless where ``has_gt`` is False).
    """
    s, k, h, w = true_observed.shape
    tobs = as_bool(true_observed).reshape(s * k, h * w)
    tocc = as_bool(true_occluded).reshape(s * k, h * w)
    has_obs = tobs.any(-1).reshape(s, k)
    has_occ = tocc.any(-1).reshape(s, k)
    ones = torch.ones(s, 1, dtype=torch.bool, device=has_obs.device)
    prev_obs = torch.cat([ones, has_obs[:, :-1]], 1)
    prev_occ = torch.cat([ones, has_occ[:, :-1]], 1)
    has_flow = (has_obs & prev_obs) | (has_occ & prev_occ)

    def reduce(per_wp: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        per_wp = per_wp.reshape(s, k).to(torch.float64)
        if per_waypoint:
            return per_wp, mask
        n = mask.sum(1)
        total = torch.where(mask, per_wp, torch.zeros_like(per_wp)).sum(1)
        return divide_no_nan(total, n.to(torch.float64)), n

    out: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    pobs = as_tensor(pred_observed).reshape(s * k, h * w)
    out["auc_observed"] = reduce(_grouped_auc(pobs, tobs), has_obs)
    out["soft_iou_observed"] = reduce(_grouped_soft_iou(pobs, tobs), has_obs)
    pocc = None
    if pred_occluded is not None:
        pocc = as_tensor(pred_occluded).reshape(s * k, h * w)
        out["auc_occluded"] = reduce(_grouped_auc(pocc, tocc), has_occ)
        out["soft_iou_occluded"] = reduce(_grouped_soft_iou(pocc, tocc), has_occ)
    if pred_flow is not None:
        pflow = as_tensor(pred_flow)
        tflow = as_tensor(true_flow)
        esum, ecount = _epe_sums(pflow.reshape(s * k, h * w, 2), tflow.reshape(s * k, h * w, 2))
        out["epe"] = reduce(divide_no_nan(esum, ecount), has_flow)
        warped = flow_warp_torch(as_tensor(flow_origin_occupancy), pflow).reshape(s * k, h * w)
        pred_all = (pobs + (pocc if pocc is not None else 0.0)).clamp(0.0, 1.0)
        true_all = tobs | tocc
        grounded = pred_all * warped
        # Argument order fixed in waymo ceb7507: (true_all, flow-grounded prediction).
        out["flow_grounded_auc"] = reduce(_grouped_auc(grounded, true_all), has_flow)
        out["flow_grounded_soft_iou"] = reduce(_grouped_soft_iou(grounded, true_all), has_flow)
    return out


def occupancy_flow_metrics(
    pred_observed: ArrayLike,
    true_observed: ArrayLike,
    true_occluded: ArrayLike,
    true_flow: ArrayLike,
    flow_origin_occupancy: ArrayLike,
    pred_occluded: ArrayLike | None = None,
    pred_flow: ArrayLike | None = None,
) -> dict[str, float]:
    """Waymo occupancy-flow metrics of one scenario.

    Args (``K`` waypoints, ``H x W`` grid):
        pred_observed: ``(K, H, W)`` predicted observed occupancy in [0, 1].
        true_observed, true_occluded: ``(K, H, W)`` binary ground truth.
        true_flow: ``(K, H, W, 2)`` backward flow ``(d_col, d_row)`` in cells.
        flow_origin_occupancy: ``(K, H, W)`` all-agent occupancy at each flow origin.
        pred_occluded: ``(K, H, W)`` or None (then no occluded metrics, and the flow-grounded
            prediction uses the observed channel alone).
        pred_flow: ``(K, H, W, 2)`` or None (then no flow metrics).
    Returns:
        ``{metric: value}`` averaged over waypoints with ground truth (0.0 where none, like
        Waymo's ``_mean([])``), plus ``num_waypoints_<metric>`` counts.
    """
    add = lambda x: None if x is None else as_tensor(x).unsqueeze(0)  # noqa: E731
    res = occupancy_flow_metrics_batched(
        add(true_observed),
        add(true_occluded),
        add(true_flow),
        add(flow_origin_occupancy),
        add(pred_observed),
        add(pred_occluded),
        add(pred_flow),
    )
    out: dict[str, float] = {}
    for key, (value, count) in res.items():
        out[key] = to_float(value[0])
        out[f"num_waypoints_{key}"] = float(count[0])
    return out


# ---------------------------------------------------------------------------------------------
# torchmetrics classes
# ---------------------------------------------------------------------------------------------


class OccupancyAUC(Metric):
    """Streaming Keras PR-AUC (100 thresholds) pooled over every cell of every update.

    This is what ``tf.keras.metrics.AUC`` does when fed batch after batch: the bucket counts are
    summed (so DDP reduction is a plain sum). For the per-scenario challenge aggregation use
    :class:`OccupancyFlowMetrics`.
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, num_thresholds: int = NUM_THRESHOLDS, **kwargs):
        super().__init__(**kwargs)
        self.num_thresholds = num_thresholds
        self.add_state("tp_bucket", torch.zeros(num_thresholds, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("fp_bucket", torch.zeros(num_thresholds, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, true: torch.Tensor) -> None:
        tp, fp = keras_pr_auc_bucket_counts(
            as_tensor(pred, torch.float32, self.device).reshape(1, -1),
            as_bool(true, self.device).reshape(1, -1),
            self.num_thresholds,
        )
        self.tp_bucket += tp[0]
        self.fp_bucket += fp[0]

    def compute(self) -> torch.Tensor:
        return keras_pr_auc_from_buckets(self.tp_bucket, self.fp_bucket)


class SoftIoU(Metric):
    """Streaming Waymo soft IoU pooled over every cell of every update (sums of p*g, p, g)."""

    full_state_update = False
    higher_is_better = True

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        for name in ("inter", "pred_sum", "true_sum"):
            self.add_state(name, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, true: torch.Tensor) -> None:
        p = as_tensor(pred, device=self.device)
        g = as_tensor(true, device=self.device)
        self.inter += (p * g).sum()
        self.pred_sum += p.sum()
        self.true_sum += g.sum()

    def compute(self) -> torch.Tensor:
        return divide_no_nan(self.inter, self.pred_sum + self.true_sum - self.inter)


class FlowEPE(Metric):
    """Streaming flow EPE pooled over all cells with non-zero true flow."""

    full_state_update = False
    higher_is_better = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("epe_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_flow: torch.Tensor, true_flow: torch.Tensor) -> None:
        s, n = _epe_sums(
            as_tensor(pred_flow, device=self.device).reshape(1, -1, 2),
            as_tensor(true_flow, device=self.device).reshape(1, -1, 2),
        )
        self.epe_sum += s[0]
        self.count += n[0]

    def compute(self) -> torch.Tensor:
        return divide_no_nan(self.epe_sum, self.count)


class OccupancyFlowMetrics(Metric):
    """Waymo occupancy-flow metrics, per scenario (batch = 1), averaged over scenarios.

    ``update`` takes ``(S, K, H, W)`` tensors (see :func:`occupancy_flow_metrics_batched`); the
    state is per-metric sums of scenario values and scenario counts, so DDP reduces by summing.
    ``compute`` returns ``{metric: mean over scenarios}`` for the metrics that were updated
    (NaN if no scenario counted).
    """

    full_state_update = False

    def __init__(self, count_empty_scenarios: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.count_empty_scenarios = count_empty_scenarios
        for key in OCC_FLOW_KEYS:
            self.add_state(f"{key}_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
            self.add_state(f"{key}_count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
            self.add_state(f"{key}_seen", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self,
        true_observed: torch.Tensor,
        true_occluded: torch.Tensor,
        true_flow: torch.Tensor,
        flow_origin_occupancy: torch.Tensor,
        pred_observed: torch.Tensor,
        pred_occluded: Optional[torch.Tensor] = None,
        pred_flow: Optional[torch.Tensor] = None,
    ) -> None:
        self.update_from_results(
            occupancy_flow_metrics_batched(
                true_observed, true_occluded, true_flow, flow_origin_occupancy, pred_observed, pred_occluded, pred_flow
            )
        )

    def update_from_results(self, res: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Add the per-scenario results of :func:`occupancy_flow_metrics_batched` (computed
        once by a caller that also needs them per scenario)."""
        for key, (value, n_wp) in res.items():
            counted = torch.ones_like(value, dtype=torch.bool) if self.count_empty_scenarios else n_wp > 0
            getattr(self, f"{key}_sum").add_(value[counted].sum().to(self.device))
            getattr(self, f"{key}_count").add_(counted.sum().to(self.device, torch.float64))
            getattr(self, f"{key}_seen").add_(float(value.numel()))

    def compute(self) -> dict[str, torch.Tensor]:
        return {
            key: safe_div(getattr(self, f"{key}_sum"), getattr(self, f"{key}_count"))
            for key in OCC_FLOW_KEYS
            if getattr(self, f"{key}_seen") > 0
        }

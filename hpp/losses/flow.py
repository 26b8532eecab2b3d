"""The Waymo occupancy-flow objective on the joint maps (observed / occluded occupancy, flow and
flow-traced occupancy), for models with the occupancy-flow heads (paper Table 5).

Reference: Waymo's occupancy-flow tutorial loss (``tutorial/tutorial_occupancy_flow.ipynb``,
``_occupancy_flow_loss``: ``_sigmoid_xe_loss`` and ``_flow_loss``), as the same authors' STrajNet
(``georgeliu233/STrajNet``, ``loss.py``, ``OGMFlow_loss``) extends it with the flow-traced term
``flow_warp_xe``. Per waypoint k (the occupancy frames), with ``O^obs``, ``O^occ`` the
predicted observed / occluded logits, ``F`` the predicted backward flow and the ground truth of
:class:`~hpp.data.batch.HPPBatch`:

* ``observed_xe``: ``mean_cells BCE(O^obs_k, occ_observed_k)``; ``occluded_xe`` the same with
  ``occ_occluded`` (Waymo: sum over the cells divided by their number, i.e. the mean).
* ``flow``: ``sum_{cells with true flow} |F_k - F^true_k|_1 / #cells`` (L1 over (d_col, d_row)):
  the loss is weighted by the ground truth, only cells whose true flow is non-zero count. Those
  are occupied cells (the flow is drawn at the agent's cells at the later frame) whose agent is
  valid at both frames and moved; stationary or newly appearing agents' cells have zero flow and
  are left out, as in the reference and in the EPE metric. (Waymo divides by half the cell
  count, its comment "(dx, dy) is counted twice" notwithstanding that the mask has one channel:
  twice this value; the factor is in the weight.)
* ``flow_trace``: ``mean_cells BCE(clip(sigma(O^obs_k) + sigma(O^occ_k), 0, 1) . W_k,
  clip(occ_observed_k + occ_occluded_k, 0, 1))`` with ``W_k`` the ground-truth flow-origin
  occupancy (all agents at frame k's origin) warped by the *predicted* flow, bilinear with zeros
  outside (the flow-grounded metric's warp; STrajNet's ``use_pred=True`` variant, which scores
  the predicted occupancy rather than the ground truth). The BCE is on probabilities, clamped
  to [1e-7, 1 - 1e-7] as Keras' ``BinaryCrossentropy(from_logits=False)`` does. Gradients reach
  the occupancy logits and, through the warp, the flow.

Each term is averaged over the waypoints that count (Waymo and STrajNet divide by the number of
waypoints); the cell means / flow sums pool the batch, as the reference's batch-flattened sums
do. STrajNet's focal-loss variant is not used.

Which frames count (``frame_valid (B, T_occ)``): the caller passes the frames whose ground truth
is recorded; a frame past the end of the log is rasterised empty, which would teach "free" where
the truth is "not recorded". The flow and flow-traced terms also need the frame's origin
recorded. A sample without any agent that counts in the joint occupancy has the constant
``EMPTY_LOGIT`` map (no parameter behind it) and is left out of the observed term
(``observed_valid``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Probability clamp of the flow-traced BCE (Keras' ``epsilon()``).
PROB_EPS = 1e-7


def masked_mean_per_frame(values: torch.Tensor, frame_valid: torch.Tensor) -> torch.Tensor:
    """Mean over the waypoints that count of the batch-pooled per-waypoint means.

    Args:
        values: ``(B, T, ...)`` per-cell values.
        frame_valid: ``(B, T)`` bool, which (sample, waypoint) maps count.
    Returns:
        A scalar; 0 (keeping the graph) when nothing counts.
    """
    b, t = frame_valid.shape
    per_map = values.reshape(b, t, -1)
    cells = per_map.shape[-1]
    weight = frame_valid.to(values.dtype)
    sums = (per_map.sum(-1) * weight).sum(0)  # (T,)
    counts = weight.sum(0) * cells
    has = counts > 0
    if not bool(has.any()):
        return values.sum() * 0.0
    return (sums[has] / counts[has]).mean()


def occupancy_xe(logits: torch.Tensor, target: torch.Tensor, frame_valid: torch.Tensor) -> torch.Tensor:
    """Waymo ``_sigmoid_xe_loss``: mean sigmoid cross-entropy over every cell.

    Args:
        logits: ``(B, T, H, W)`` occupancy logits.
        target: ``(B, T, H, W)`` binary ground truth.
        frame_valid: ``(B, T)`` bool, which maps count (others get zero gradient).
    """
    per_cell = F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), reduction="none")
    return masked_mean_per_frame(per_cell, frame_valid)


def flow_l1(pred_flow: torch.Tensor, true_flow: torch.Tensor, frame_valid: torch.Tensor) -> torch.Tensor:
    """Waymo ``_flow_loss`` (up to its factor 2, see the module doc): per waypoint
    ``sum |pred - true|_1 / #cells`` over the cells whose true flow is non-zero, pooled over the
    batch, then the mean over the waypoints that have such a cell.

    Args:
        pred_flow, true_flow: ``(B, T, H, W, 2)`` backward flow (d_col, d_row) in cells.
        frame_valid: ``(B, T)`` bool, the maps (frame and its origin recorded) that count.
    """
    moving = (true_flow != 0).any(-1) & frame_valid[:, :, None, None]  # (B, T, H, W)
    l1 = (pred_flow - true_flow).abs().sum(-1) * moving
    b, t = frame_valid.shape
    sums = l1.reshape(b, t, -1).sum(-1).sum(0)  # (T,)
    counts = moving.reshape(b, t, -1).sum(-1).sum(0)
    has = counts > 0
    if not bool(has.any()):
        return pred_flow.sum() * 0.0
    return (sums[has] / counts[has].to(sums.dtype)).mean()


def warp_by_flow(origin: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Differentiable backward warp: ``out[r, c] = bilinear(origin, r + d_row, c + d_col)``, zero
    outside the grid (the flow-grounded metric's warp,
    :func:`hpp.metrics.occupancy_flow.flow_warp_torch`, through ``grid_sample`` so the flow
    gets a gradient).

    Args:
        origin: ``(B, T, H, W)`` occupancy at each frame's flow origin.
        flow: ``(B, T, H, W, 2)`` (d_col, d_row) in cells.
    Returns:
        ``(B, T, H, W)`` in the dtype of ``flow``.
    """
    b, t, h, w = origin.shape
    cols = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, 1, 1, w)
    rows = torch.arange(h, dtype=flow.dtype, device=flow.device).view(1, 1, h, 1)
    # align_corners=True: -1 and 1 are the centres of the first and last cells.
    gx = (cols + flow[..., 0]) * (2.0 / max(w - 1, 1)) - 1.0
    gy = (rows + flow[..., 1]) * (2.0 / max(h - 1, 1)) - 1.0
    grid = torch.stack((gx, gy), dim=-1).reshape(b * t, h, w, 2)
    image = origin.to(flow.dtype).reshape(b * t, 1, h, w)
    out = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(b, t, h, w)


def flow_trace_xe(
    observed_logits: torch.Tensor,
    occluded_logits: torch.Tensor | None,
    pred_flow: torch.Tensor,
    flow_origin_occupancy: torch.Tensor,
    true_observed: torch.Tensor,
    true_occluded: torch.Tensor,
    frame_valid: torch.Tensor,
) -> torch.Tensor:
    """STrajNet's ``flow_warp_xe`` on the predictions: BCE of
    ``clip(sigma(O^obs) + sigma(O^occ), 0, 1) * warp(origin, F)`` against the all-agent ground
    truth, mean over cells, averaged over the waypoints that count.

    Args:
        observed_logits, occluded_logits: ``(B, T, H, W)`` (occluded ``None``: observed alone,
            as the flow-grounded metric does without an occluded prediction).
        pred_flow: ``(B, T, H, W, 2)``.
        flow_origin_occupancy, true_observed, true_occluded: ``(B, T, H, W)`` ground truth.
        frame_valid: ``(B, T)`` bool (frame and its origin recorded).
    """
    prob = observed_logits.sigmoid()
    if occluded_logits is not None:
        prob = prob + occluded_logits.sigmoid()
    traced = prob.clamp(0.0, 1.0) * warp_by_flow(flow_origin_occupancy, pred_flow)
    target = (true_observed | true_occluded).to(traced.dtype)
    per_cell = F.binary_cross_entropy(traced.clamp(PROB_EPS, 1.0 - PROB_EPS), target, reduction="none")
    return masked_mean_per_frame(per_cell, frame_valid)

"""BEV pictures of HPP's predictions (paper Figs. 6 and 8), from one sample of a batch.

* :func:`render_prediction`: map, agents, marginal predictions (modes, alpha by score), the
  network plan and the refined plan, the logged futures dotted, and the joint occupancy heat map
  per future frame; for a model with the occupancy-flow heads also the occluded occupancy and
  the predicted backward flow beside the ground-truth flow, per frame (:func:`flow_image`).
* :func:`render_attention_masks`: per occupancy scale, the learnable attention masks M^l beside
  the predicted and the ground-truth occupancy at a few frames (Fig. 6).

Plots use the ego frame with the ego heading up (plot x = -y, plot y = x), like the rasters.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from hpp.data.batch import MAP_TYPES, HPPBatch  # noqa: E402
from hpp.sim.collision import box_corners  # noqa: E402
from hpp.viz import save_figure  # noqa: E402

_MAP_STYLE = {
    "LANE": ("#b8c4d6", 0.8, "--"),
    "ROAD_LINE": ("#9a9a9a", 0.8, "-"),
    "ROAD_EDGE": ("#333333", 1.3, "-"),
    "CROSSWALK": ("#e0c060", 1.0, "-"),
    "SPEED_BUMP": ("#c08040", 1.0, "-"),
    "DRIVEWAY": ("#c0c0c0", 0.6, ":"),
    "UNKNOWN": ("#dddddd", 0.5, ":"),
}
_AGENT_COLOURS = {1: "#1f77b4", 2: "#ff7f0e", 3: "#2ca02c", 4: "#8c564b"}


def _plot_xy(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return -xy[..., 1], xy[..., 0]


def _np(x: torch.Tensor | np.ndarray | None) -> np.ndarray | None:
    if x is None:
        return None
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _draw_map(ax, batch: HPPBatch, i: int) -> None:
    points, valid = _np(batch.map_points[i]), _np(batch.map_point_valid[i])
    types = _np(batch.map_type[i])
    for polyline, point_valid, kind, ok in zip(points, valid, types, _np(batch.map_valid[i])):
        if not ok:
            continue
        name = MAP_TYPES[int(kind)]
        style = next((v for k, v in _MAP_STYLE.items() if name.startswith(k)), _MAP_STYLE["UNKNOWN"])
        px, py = _plot_xy(polyline[point_valid, :2])
        ax.plot(px, py, color=style[0], lw=style[1], ls=style[2], zorder=1)


def _draw_agents(ax, batch: HPPBatch, i: int) -> None:
    current = _np(batch.agent_history[i, :, -1])
    valid = _np(batch.agent_valid[i])
    types = _np(batch.agent_type[i])
    boxes = np.stack(
        [current[:, 0], current[:, 1], np.arctan2(current[:, 3], current[:, 2]), current[:, 6], current[:, 7]], -1
    )
    corners = box_corners(boxes)
    for slot in np.flatnonzero(valid):
        colour = "#d62728" if slot == 0 else _AGENT_COLOURS.get(int(types[slot]), "#7f7f7f")
        px, py = _plot_xy(corners[slot])
        ax.fill(px, py, color=colour, alpha=0.85, zorder=4, lw=0.5, ec="k")


def flow_image(flow: np.ndarray, max_cells: float, weight: np.ndarray | None = None) -> np.ndarray:
    """``(H, W, 3)`` RGB picture of a backward flow field ``(H, W, 2)`` (d_col, d_row) in cells:
    hue = the direction of motion (the opposite of the backward flow, so a vehicle driving up
    the image has the hue of "up"), brightness = its length over ``max_cells`` (clipped),
    multiplied by ``weight (H, W)`` in [0, 1] where given (e.g. the predicted occupancy: the
    flow of an empty cell means nothing)."""
    from matplotlib.colors import hsv_to_rgb

    motion_col, motion_row = -flow[..., 0], -flow[..., 1]
    # Angle in the picture, counter-clockwise from "right" with rows growing downwards.
    hue = (np.arctan2(-motion_row, motion_col) / (2 * np.pi)) % 1.0
    value = np.clip(np.hypot(motion_col, motion_row) / max(float(max_cells), 1e-6), 0.0, 1.0)
    if weight is not None:
        value = value * np.clip(weight, 0.0, 1.0)
    return hsv_to_rgb(np.stack([hue, np.ones_like(hue), value], axis=-1))


def render_prediction(
    batch: HPPBatch,
    prediction: Any,
    out_png: str | os.PathLike,
    index: int = 0,
    extent_m: float = 40.0,
    title: str | None = None,
    occupancy_frames: Sequence[int] | None = None,
    dt: float = 0.1,
) -> Path:
    """Write the Fig. 8-style figure of sample ``index``.

    Args:
        batch: the input batch.
        prediction: an :class:`hpp.inference.Prediction` (``trajectories (B, N_A, M, T, 2)``,
            ``scores (B, N_A, M)``, ``plan (B, T_p, 2)``, optional ``refined_plan``,
            ``occupancy (B, T_occ, H, W)``, ``occluded_occupancy (B, T_occ, H, W)`` and ``flow
            (B, T_occ, H, W, 2)``). Per frame the panels show the observed occupancy O (ground
            truth outlined), then, when given, the occluded occupancy (its ground truth
            outlined), the predicted flow weighted by the predicted occupancy
            (``clip(O + O_occ, 0, 1)``) and the ground-truth flow (:func:`flow_image`, one
            brightness scale for both: the largest ground-truth flow of the sample).
        extent_m: half-width of the left panel.
        occupancy_frames: 1-based future steps of the occupancy frames (panel titles).
    """
    i = index
    occupancy = _np(prediction.occupancy[i]) if prediction.occupancy is not None else None
    occluded = getattr(prediction, "occluded_occupancy", None)
    occluded = _np(occluded[i]) if occluded is not None else None
    flow = getattr(prediction, "flow", None)
    flow = _np(flow[i]) if flow is not None and occupancy is not None else None
    frames = 0 if occupancy is None else occupancy.shape[0]
    columns = min(frames, 5)
    rows_per_kind = (frames + columns - 1) // columns if frames else 0
    kinds = 1 + (occluded is not None) + 2 * (flow is not None)
    rows = rows_per_kind * kinds
    fig = plt.figure(figsize=(7 + 2.2 * columns, max(7.0, 2.4 * rows)))
    grid = fig.add_gridspec(max(rows, 1), 1 + columns, width_ratios=[3.2] + [1] * columns)
    ax = fig.add_subplot(grid[:, 0])
    _draw_map(ax, batch, i)
    future, future_valid = _np(batch.agent_future[i]), _np(batch.agent_future_valid[i])
    valid = _np(batch.agent_valid[i])
    trajectories, scores = _np(prediction.trajectories[i]), _np(prediction.scores[i])
    for slot in np.flatnonzero(valid):
        if slot > 0:
            top = scores[slot].max() if scores[slot].max() > 0 else 1.0
            for mode in range(trajectories.shape[1]):
                px, py = _plot_xy(trajectories[slot, mode])
                ax.plot(
                    px,
                    py,
                    color="#1f77b4",
                    lw=1.2,
                    alpha=float(np.clip(0.15 + 0.85 * scores[slot, mode] / top, 0.0, 1.0)),
                    zorder=3,
                )
        px, py = _plot_xy(future[slot, future_valid[slot], :2])
        ax.plot(px, py, ":", color="k", lw=1.0, zorder=5)
    _draw_agents(ax, batch, i)
    px, py = _plot_xy(_np(prediction.plan[i]))
    ax.plot(px, py, "-", color="#d62728", lw=2.2, zorder=6, label="network plan")
    if prediction.refined_plan is not None:
        px, py = _plot_xy(_np(prediction.refined_plan[i]))
        ax.plot(px, py, "-", color="#e377c2", lw=2.0, zorder=7, label="refined plan")
    ax.plot([], [], ":", color="k", label="logged future")
    ax.plot([], [], color="#1f77b4", label="predicted modes (alpha = score)")
    ax.set_xlim(-extent_m, extent_m)
    ax.set_ylim(-extent_m * 0.5, extent_m * 1.5)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m)")
    ax.set_ylabel("x (m), ego heading up")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(title or f"scenario {batch.scenario_id[i]}")
    true_flow = _np(batch.flow[i])
    flow_scale = float(np.abs(true_flow).max()) if flow is not None else 1.0
    flow_scale = max(flow_scale, 1.0)
    predicted_all = None
    if flow is not None:
        predicted_all = occupancy + (occluded if occluded is not None else 0.0)

    def panel(kind: int, frame: int):
        sub = fig.add_subplot(grid[kind * rows_per_kind + frame // columns, 1 + frame % columns])
        sub.set_xticks([])
        sub.set_yticks([])
        return sub

    for frame in range(frames):
        step = occupancy_frames[frame] if occupancy_frames is not None else frame + 1
        when = f"+{step * dt:.1f} s"
        sub = panel(0, frame)
        sub.imshow(occupancy[frame], cmap="magma", vmin=0, vmax=1, interpolation="nearest")
        gt = _np(batch.occ_observed[i, frame])
        if gt.any():
            sub.contour(gt.astype(float), levels=[0.5], colors="#00d0ff", linewidths=0.6)
        sub.set_title(f"O at {when}", fontsize=8)
        kind = 1
        if occluded is not None:
            sub = panel(kind, frame)
            sub.imshow(occluded[frame], cmap="magma", vmin=0, vmax=1, interpolation="nearest")
            gt = _np(batch.occ_occluded[i, frame])
            if gt.any():
                sub.contour(gt.astype(float), levels=[0.5], colors="#00d0ff", linewidths=0.6)
            sub.set_title(f"occluded O at {when}", fontsize=8)
            kind += 1
        if flow is not None:
            sub = panel(kind, frame)
            sub.imshow(flow_image(flow[frame], flow_scale, predicted_all[frame]), interpolation="nearest")
            sub.set_title(f"flow x O at {when}", fontsize=8)
            sub = panel(kind + 1, frame)
            sub.imshow(flow_image(true_flow[frame], flow_scale), interpolation="nearest")
            sub.set_title(f"true flow at {when}", fontsize=8)
    if flow is not None:
        fig.text(
            0.99,
            0.005,
            f"flow: hue = direction of motion, brightness = length (full at {flow_scale:.0f} cells)",
            ha="right",
            va="bottom",
            fontsize=7,
        )
    return save_figure(fig, out_png, dpi=90)


def render_attention_masks(
    batch: HPPBatch, output: Any, out_png: str | os.PathLike, index: int = 0, frames: Sequence[int] | None = None
) -> Path:
    """Fig. 6: rows = attention-mask scales (coarsest first), then predicted joint occupancy, then
    ground truth; columns = occupancy frames. Masks are shown as max over valid agents of σ(M^l)."""
    i = index
    valid = batch.agent_valid[i].bool()
    masks = [m[i][..., valid].sigmoid().amax(-1).float() for m in output.attention_mask_logits]
    predicted = output.occ_joint_logits[i].sigmoid().float()
    truth = batch.occ_observed[i].float()
    total = predicted.shape[0]
    frames = list(frames) if frames is not None else sorted({0, total // 2, total - 1})
    rows = [(f"M scale {k} ({m.shape[1]}x{m.shape[2]})", m) for k, m in enumerate(masks)]
    rows += [("predicted O", predicted), ("ground truth O", truth)]
    fig, axes = plt.subplots(len(rows), len(frames), figsize=(2.3 * len(frames), 2.3 * len(rows)), squeeze=False)
    for r, (name, images) in enumerate(rows):
        for c, frame in enumerate(frames):
            ax = axes[r, c]
            ax.imshow(_np(images[frame]), cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(name, fontsize=8)
            if r == 0:
                ax.set_title(f"frame {frame}", fontsize=8)
    fig.suptitle(f"attention masks vs occupancy, scenario {batch.scenario_id[i]}", fontsize=9)
    return save_figure(fig, out_png, dpi=90)

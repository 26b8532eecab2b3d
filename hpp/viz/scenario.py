"""Picture of one sample: the scene in the ego frame next to its rasters, to check them by eye.

Both panels are drawn heading up (the ego's +x towards the top, its left on the left), so boxes
in the left panel should sit on the occupancy in the right one.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hpp.config import DataConfig
from hpp.data.features import select_agents
from hpp.data.raster import BEV_CHANNEL_NAMES, rasterize_sample, world_to_ego
from hpp.data.scenario import HEADING, LENGTH, WIDTH, MapKind, ObjectType, Scenario, X, Y
from hpp.sim.collision import box_corners
from hpp.viz import save_figure

#: Box colours per :class:`ObjectType` (the ego is drawn in ``_EGO_COLOUR``).
_TYPE_COLOURS = {
    int(ObjectType.VEHICLE): "#1f77b4",
    int(ObjectType.PEDESTRIAN): "#ff7f0e",
    int(ObjectType.CYCLIST): "#2ca02c",
}
_OTHER_COLOUR = "#7f7f7f"
_EGO_COLOUR = "#d62728"
_MAP_STYLE = {
    MapKind.LANE: dict(color="#9fb4c7", lw=0.6, ls="--"),
    MapKind.ROAD_LINE: dict(color="#8c8c8c", lw=0.8),
    MapKind.ROAD_EDGE: dict(color="#202020", lw=1.2),
}
#: RGB of the raster layers in the right panel (later layers paint over earlier ones).
_LAYER_RGB = {
    "lane_centers": (0.80, 0.85, 0.90),
    "road_lines": (0.65, 0.65, 0.65),
    "road_edges": (0.25, 0.25, 0.25),
    "crosswalks": (0.98, 0.93, 0.70),
    "occluded": (0.95, 0.45, 0.10),
    "now": (0.20, 0.65, 0.25),
    "ego": (0.84, 0.15, 0.16),
}


def _to_plot(xy: np.ndarray) -> np.ndarray:
    """Ego-frame (x forward, y left) to plot coordinates (horizontal = -y, vertical = x)."""
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def render_scenario(
    scenario: Scenario,
    cfg: DataConfig,
    current_index: int,
    out_png: str | os.PathLike,
    ego_row: int | None = None,
    route: np.ndarray | None = None,
) -> Path:
    """Draw one sample to a PNG.

    Left: the scene in the ego frame at ``current_index`` (lanes dashed, road lines grey, road
    edges black, crosswalks yellow), the agents valid now as boxes with a heading tick (ego red),
    the ego's logged future dotted, the optional route, and the grid's outline. Right: the grid
    rasters of :func:`hpp.data.raster.rasterize_sample`: roadgraph channels, the joint future
    occupancy (observed: blue, later frames lighter; occluded: orange), the all-agent occupancy at
    the current step (green), the ego slot's future (red) and the backward flow of frame 0 (arrows
    point to where the occupied cell's agent came from).

    Args:
        scenario: the scenario.
        cfg: the preset (grid, frames).
        current_index: the current step (native timeline).
        out_png: where to write the picture.
        ego_row: the ego's track row (default ``scenario.sdc_index``).
        route: optional ``(R, 2)`` route points in the ego frame, metres.

    Returns:
        The path written.

    Raises:
        ValueError: ``current_index`` outside the log, or the ego not valid at it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Patch, Rectangle

    ego_row = scenario.sdc_index if ego_row is None else int(ego_row)
    if not 0 <= current_index < scenario.num_steps:
        raise ValueError(
            f"step {current_index} is outside scenario {scenario.scenario_id} ({scenario.num_steps} steps)"
        )
    if not 0 <= ego_row < scenario.num_tracks or not scenario.valid[ego_row, current_index]:
        raise ValueError(
            f"ego track row {ego_row} is not valid at step {current_index} of scenario {scenario.scenario_id}"
        )
    ego_state = scenario.states[ego_row, current_index]
    ego_pose = np.array([ego_state[X], ego_state[Y], ego_state[HEADING]])
    agent_rows, _ = select_agents(scenario, current_index, ego_row, cfg.num_agents)  # as the features
    rasters = rasterize_sample(scenario, current_index, ego_pose, agent_rows, cfg)

    ppm = cfg.pixels_per_meter
    # Grid extent in plot coordinates (-y, x), cell edges included.
    left, right = (-0.5 - cfg.ego_col) / ppm, (cfg.grid_width - 0.5 - cfg.ego_col) / ppm
    bottom, top = (cfg.ego_row - cfg.grid_height + 0.5) / ppm, (cfg.ego_row + 0.5) / ppm
    margin = 8.0

    fig, (ax_map, ax_grid) = plt.subplots(1, 2, figsize=(15, 8.5))

    # --- left: the scene -------------------------------------------------------------------
    for kind, style in _MAP_STYLE.items():
        lines = [
            _to_plot(world_to_ego(f.points[:, :2], ego_pose))
            for f in scenario.features_of_kind(kind)
            if len(f.points) >= 2
        ]
        if lines:
            ax_map.add_collection(LineCollection(lines, zorder=1, **style))
    walks = [
        _to_plot(world_to_ego(f.points[:, :2], ego_pose))
        for f in scenario.features_of_kind(MapKind.CROSSWALK)
        if len(f.points) >= 3
    ]
    if walks:
        ax_map.add_collection(PolyCollection(walks, facecolor="#f7e6a0", edgecolor="#c8b060", lw=0.5, zorder=0))
    stops = [
        world_to_ego(f.points[0, :2], ego_pose) for f in scenario.features_of_kind(MapKind.STOP_SIGN) if len(f.points)
    ]
    if stops:
        stops_xy = _to_plot(np.array(stops))
        ax_map.scatter(stops_xy[:, 0], stops_xy[:, 1], marker="8", s=40, color="#c00000", zorder=2)

    now = np.nonzero(scenario.valid[:, current_index])[0]
    state = scenario.states[now, current_index]
    centre = world_to_ego(state[:, [X, Y]], ego_pose)
    heading = state[:, HEADING] - ego_pose[2]
    corners = box_corners(np.stack([centre[:, 0], centre[:, 1], heading, state[:, LENGTH], state[:, WIDTH]], -1))
    colours = [
        _EGO_COLOUR if row == ego_row else _TYPE_COLOURS.get(int(scenario.object_types[row]), _OTHER_COLOUR)
        for row in now
    ]
    ax_map.add_collection(
        PolyCollection(list(_to_plot(corners)), facecolor=colours, edgecolor="black", lw=0.5, alpha=0.8, zorder=4)
    )
    nose = centre + 0.5 * state[:, LENGTH, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    ticks = np.stack([_to_plot(centre), _to_plot(nose)], axis=1)
    ax_map.add_collection(LineCollection(list(ticks), color="black", lw=0.8, zorder=5))
    in_slot = set(int(r) for r in agent_rows if r >= 0)
    for row, xy in zip(now, _to_plot(centre)):
        if row in in_slot and row != ego_row:
            ax_map.plot(*xy, marker="o", ms=2, color="white", zorder=6)

    future = scenario.valid[ego_row, current_index:]
    ego_future = world_to_ego(scenario.states[ego_row, current_index:][future][:, [X, Y]], ego_pose)
    if len(ego_future) > 1:
        ax_map.plot(*_to_plot(ego_future).T, ls=":", lw=1.8, color=_EGO_COLOUR, zorder=6, label="ego logged future")
    if route is not None and len(route):
        route = np.asarray(route, dtype=np.float64).reshape(-1, 2)
        ax_map.plot(*_to_plot(route).T, lw=2.0, color="#17becf", alpha=0.8, zorder=3, label="route")
    ax_map.add_patch(
        Rectangle(
            (left, bottom), right - left, top - bottom, fill=False, ls="--", lw=0.8, edgecolor="#555555", zorder=7
        )
    )
    ax_map.set_xlim(left - margin, right + margin)
    ax_map.set_ylim(bottom - margin, top + margin)
    ax_map.set_aspect("equal")
    ax_map.set_xlabel("-y (m, ego frame; left is left)")
    ax_map.set_ylabel("x (m, ego heading up)")
    handles = [
        Patch(color=_EGO_COLOUR, label="ego"),
        Patch(color=_TYPE_COLOURS[1], label="vehicle"),
        Patch(color=_TYPE_COLOURS[2], label="pedestrian"),
        Patch(color=_TYPE_COLOURS[3], label="cyclist"),
    ]
    ax_map.legend(
        handles=handles + ax_map.get_legend_handles_labels()[0],
        loc="upper center",
        bbox_to_anchor=(0.5, -0.08),
        ncol=6,
        fontsize=8,
        frameon=False,
    )
    ax_map.set_title("scene in the ego frame at the current step\n(dashed box: the raster grid)", fontsize=9)

    # --- right: the rasters ------------------------------------------------------------------
    names = BEV_CHANNEL_NAMES(cfg)
    image = np.ones((cfg.grid_height, cfg.grid_width, 3))
    for name in ("crosswalks", "lane_centers", "road_lines", "road_edges"):
        image[rasters["bev_raster"][names.index(name)] > 0] = _LAYER_RGB[name]
    frames = cfg.num_occupancy_frames
    # Observed frames: dark blue (first) to light blue (last); the earliest frame paints last.
    for k in reversed(range(frames)):
        shade = k / max(frames - 1, 1)
        image[rasters["occ_observed"][k]] = (0.10 + 0.55 * shade, 0.30 + 0.50 * shade, 0.75 + 0.20 * shade)
    image[rasters["occ_occluded"].any(axis=0)] = _LAYER_RGB["occluded"]
    image[rasters["occ_agents"][..., 0].any(axis=0)] = _LAYER_RGB["ego"]
    image[rasters["flow_origin_occupancy"][0]] = _LAYER_RGB["now"]
    ax_grid.imshow(image, interpolation="nearest", origin="upper")
    flow = rasters["flow"][0]
    step = max(cfg.grid_height // 32, 2)
    rr, cc = np.mgrid[0 : cfg.grid_height : step, 0 : cfg.grid_width : step]
    moving = np.hypot(flow[rr, cc, 0], flow[rr, cc, 1]) > 0.5
    if moving.any():
        ax_grid.quiver(
            cc[moving],
            rr[moving],
            flow[rr, cc, 0][moving],
            flow[rr, cc, 1][moving],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color="black",
            width=0.002,
            alpha=0.7,
        )
    ax_grid.plot(cfg.ego_col, cfg.ego_row, marker="+", ms=10, color="black")
    ax_grid.set_xlim(-0.5, cfg.grid_width - 0.5)
    ax_grid.set_ylim(cfg.grid_height - 0.5, -0.5)
    ax_grid.set_xlabel("col")
    ax_grid.set_ylabel("row")
    legend = [
        Patch(color=(0.10, 0.30, 0.75), label="observed (first frame)"),
        Patch(color=(0.65, 0.80, 0.95), label="observed (last frame)"),
        Patch(color=_LAYER_RGB["occluded"], label="occluded (any frame)"),
        Patch(color=_LAYER_RGB["ego"], label="ego slot future"),
        Patch(color=_LAYER_RGB["now"], label="all agents now"),
        Patch(color=_LAYER_RGB["road_edges"], label="road edge"),
        Patch(color=_LAYER_RGB["crosswalks"], label="crosswalk"),
    ]
    ax_grid.legend(handles=legend, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=4, fontsize=8, frameon=False)
    steps = [current_index + f * cfg.native_stride(scenario.dt) for f in cfg.occupancy_frames]
    ax_grid.set_title(
        f"rasters: {cfg.grid_height}x{cfg.grid_width} @ {ppm:g} px/m, ego (+) at "
        f"({cfg.ego_row}, {cfg.ego_col})\nframes at steps {steps[0]}..{steps[-1]}, "
        f"arrows: backward flow of frame 0",
        fontsize=9,
    )

    fig.suptitle(f"scenario {scenario.scenario_id}  step {current_index}  preset {cfg.name}")
    return save_figure(fig, out_png, dpi=110)

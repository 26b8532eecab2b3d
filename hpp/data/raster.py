"""BEV rasters on the ego-centred grid: the visual input and the occupancy/flow ground truth.

Grid convention (see :mod:`hpp.config`): the ego sits at cell (``ego_row``, ``ego_col``) heading
up (towards row 0), its left towards column 0. An ego-frame point (x forward, y left, metres) lands
in ``row = ego_row - round(x * ppm)``, ``col = ego_col - round(y * ppm)`` (``round`` is numpy's
round-half-to-even, like ``tf.round`` in Waymo's renderer); cells outside ``[0, H) x [0, W)`` are
dropped.

Ground truth follows Waymo's occupancy-flow renderer (``occupancy_flow_renderer.py``, see
``specs/metrics.md`` §1.2):

* every box is sampled with ``box_points_length x box_points_width`` interior points (corners
  included, see :func:`box_points`); the points are scattered into the grid and the result is
  clipped to {0, 1} (so occupancy is binary);
* ``occ_observed``: agents of ``cfg.occupancy_types`` valid at the current step; ``occ_occluded``:
  the same types, not valid at the current step but valid at that frame's step. (Waymo's renderer
  calls an agent "observed" if it is valid at *any* history step; we follow our spec, which says
  the current step. The two differ only for agents that vanish just before the current step.)
  The ego is excluded unless ``cfg.occupancy_include_ego``;
* ``flow``: backward flow ``(d_col, d_row) = grid(t - flow_interval) - grid(t)`` per box point, in
  grid cells (differences of the *rounded* cell coordinates, as Waymo does), stored at the point's
  cell at time t and averaged over the points that fall in that cell; an agent contributes only
  where it is valid at both steps. Both observed and occluded agents contribute. An agent driving
  forward (towards row 0) therefore has a positive ``d_row``: its earlier position is further down;
* ``flow_origin_occupancy[k]``: observed + occluded occupancy at the flow's origin step
  ``frame_k - flow_interval``, which is frame k-1 (the current step for k = 0) in every preset
  because the occupancy frames are ``flow_interval`` apart.

Time indexing: an offset ``o`` (in subsampled steps) is the native step
``current_index + o * cfg.native_stride(scenario.dt)``; steps outside the log give empty (all False) frames.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from hpp.config import DataConfig
from hpp.data.scenario import HEADING, LENGTH, WIDTH, MapKind, Scenario, X, Y

#: Names of the roadgraph channels, in order, after the past-occupancy channels.
ROADGRAPH_CHANNELS = ("lane_centers", "road_lines", "road_edges", "crosswalks")
#: Spacing of the samples along map segments, in cells (half a cell leaves no gaps).
_SEGMENT_SAMPLE_SPACING_CELLS = 0.5


def BEV_CHANNEL_NAMES(cfg: DataConfig) -> tuple[str, ...]:  # noqa: N802 (a documented "constant")
    """Channel order of ``bev_raster``.

    1. ``past_occupancy_{o:+d}`` for each offset ``o`` of ``cfg.raster_history`` (subsampled steps,
       <= 0): occupancy of every valid agent, of any type, except the ego (the ego is always at
       the grid centre, so it would carry no information), sampled as in the ground truth.
    2. ``lane_centers``, ``road_lines``, ``road_edges``: polylines drawn one cell wide.
    3. ``crosswalks``: polygons filled (cell centres inside) and outlined.

    All channels hold 0.0 or 1.0.
    """
    return tuple(f"past_occupancy_{int(o):+d}" for o in cfg.raster_history) + ROADGRAPH_CHANNELS


def bev_channels(cfg: DataConfig) -> int:
    """C_bev, the number of channels of ``bev_raster``."""
    return len(cfg.raster_history) + len(ROADGRAPH_CHANNELS)


# ------------------------------------------------------------------------------------------
# Reusable geometry helpers.
# ------------------------------------------------------------------------------------------


def world_to_ego(points: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World-frame points to the ego frame (origin at the ego, +x along its heading, +y left).

    Args:
        points: ``(..., 2)`` world x, y in metres.
        ego_pose: ``(3,)`` ego [x, y, heading] in the world frame.

    Returns:
        ``(..., 2)`` float64 ego-frame x, y.
    """
    points = np.asarray(points, dtype=np.float64)
    ego_pose = np.asarray(ego_pose, dtype=np.float64)
    cos, sin = np.cos(ego_pose[2]), np.sin(ego_pose[2])
    dx = points[..., 0] - ego_pose[0]
    dy = points[..., 1] - ego_pose[1]
    # Rotation by -heading.
    return np.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=-1)


def ego_to_grid(points_xy: np.ndarray, cfg: DataConfig) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points to grid cells (no bounds check; see :func:`in_grid`).

    Args:
        points_xy: ``(..., 2)`` ego-frame x (forward), y (left) in metres.
        cfg: the grid (``pixels_per_meter``, ``ego_row``, ``ego_col``).

    Returns:
        ``(rows, cols)``, each ``(...)`` int64: ``row = ego_row - round(x * ppm)``,
        ``col = ego_col - round(y * ppm)``.
    """
    points_xy = np.asarray(points_xy, dtype=np.float64)
    ppm = cfg.pixels_per_meter
    rows = cfg.ego_row - np.rint(points_xy[..., 0] * ppm).astype(np.int64)
    cols = cfg.ego_col - np.rint(points_xy[..., 1] * ppm).astype(np.int64)
    return rows, cols


def grid_to_ego(rows: np.ndarray, cols: np.ndarray, cfg: DataConfig) -> np.ndarray:
    """Cell centres in the ego frame (the inverse of :func:`ego_to_grid` on cell centres).

    Args:
        rows, cols: ``(...)`` cell indices (ints or fractional cell coordinates).

    Returns:
        ``(..., 2)`` float64 ego-frame x, y in metres.
    """
    ppm = cfg.pixels_per_meter
    x = (cfg.ego_row - np.asarray(rows, dtype=np.float64)) / ppm
    y = (cfg.ego_col - np.asarray(cols, dtype=np.float64)) / ppm
    return np.stack([x, y], axis=-1)


def in_grid(rows: np.ndarray, cols: np.ndarray, cfg: DataConfig) -> np.ndarray:
    """``(...)`` bool: the cells lie inside the ``grid_height x grid_width`` grid."""
    rows, cols = np.asarray(rows), np.asarray(cols)
    return (rows >= 0) & (rows < cfg.grid_height) & (cols >= 0) & (cols < cfg.grid_width)


def _unit_box_grid(n_len: int, n_wid: int) -> tuple[np.ndarray, np.ndarray]:
    """``(n_len*n_wid,)`` unit-square sample offsets in [-0.5, 0.5], Waymo's ordering (length
    index outer); a side with one point samples the centre line."""
    if n_len < 1 or n_wid < 1:
        raise ValueError(f"box_points needs >= 1 point per side, got {n_len} x {n_wid}")
    u_len = np.linspace(-0.5, 0.5, n_len) if n_len > 1 else np.zeros(1)
    u_wid = np.linspace(-0.5, 0.5, n_wid) if n_wid > 1 else np.zeros(1)
    return np.repeat(u_len, n_wid), np.tile(u_wid, n_len)


def box_points(
    centers: np.ndarray, headings: np.ndarray, lengths: np.ndarray, widths: np.ndarray, n_len: int, n_wid: int
) -> np.ndarray:
    """Interior sample points of oriented boxes (Waymo's ``_sample_points_from_agent_boxes``).

    A regular ``n_len x n_wid`` lattice over the box, edges and corners included: along the
    length the offsets are ``linspace(-L/2, L/2, n_len)`` (the centre if ``n_len == 1``), the
    same across the width; point ``i * n_wid + j`` is length sample i, width sample j.

    Args:
        centers: ``(K, 2)`` box centres (any frame).
        headings: ``(K,)`` box headings in that frame (radians, length axis).
        lengths, widths: ``(K,)`` box sizes (or scalars), metres.
        n_len, n_wid: points per side along the length and the width.

    Returns:
        ``(K, n_len * n_wid, 2)`` float64 points in the frame of ``centers``.
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    k = centers.shape[0]
    headings = np.broadcast_to(np.asarray(headings, dtype=np.float64), (k,))
    lengths = np.broadcast_to(np.asarray(lengths, dtype=np.float64), (k,))
    widths = np.broadcast_to(np.asarray(widths, dtype=np.float64), (k,))
    u_len, u_wid = _unit_box_grid(n_len, n_wid)
    cos, sin = np.cos(headings)[:, None], np.sin(headings)[:, None]
    along = lengths[:, None] * u_len[None]
    across = widths[:, None] * u_wid[None]
    x = centers[:, 0:1] + cos * along - sin * across
    y = centers[:, 1:2] + sin * along + cos * across
    return np.stack([x, y], axis=-1)


# ------------------------------------------------------------------------------------------
# Map geometry, prepared once per scenario.
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _MapGeometry:
    """World-frame map segments per roadgraph channel, and the crosswalk polygons.

    segments: one ``(S, 2, 2)`` float64 array of segment end points per :data:`ROADGRAPH_CHANNELS`
        entry (crosswalk outlines included).
    polygons: ``(G, E + 1, 2)`` float64 closed crosswalk rings, padded by repeating the last
        vertex (zero-length edges never cross a scanline).
    """

    segments: tuple[np.ndarray, ...]
    polygons: np.ndarray


_MAP_CACHE: "weakref.WeakKeyDictionary[Scenario, _MapGeometry]" = weakref.WeakKeyDictionary()
_CHANNEL_KINDS = (MapKind.LANE, MapKind.ROAD_LINE, MapKind.ROAD_EDGE, MapKind.CROSSWALK)


def _segments_of(polylines: list[np.ndarray]) -> np.ndarray:
    if not polylines:
        return np.zeros((0, 2, 2))
    starts = [p[:-1] for p in polylines if len(p) >= 2]
    ends = [p[1:] for p in polylines if len(p) >= 2]
    # A single-point feature becomes a zero-length segment so it still shows up.
    singles = [p for p in polylines if len(p) == 1]
    starts += singles
    ends += singles
    return np.stack([np.concatenate(starts), np.concatenate(ends)], axis=1)


def _map_geometry(scenario: Scenario) -> _MapGeometry:
    """The scenario's map as segments (cached per scenario object: samples of one scenario share
    it)."""
    cached = _MAP_CACHE.get(scenario)
    if cached is not None:
        return cached
    per_kind: dict[MapKind, list[np.ndarray]] = {kind: [] for kind in _CHANNEL_KINDS}
    rings: list[np.ndarray] = []
    for feature in scenario.map_features:
        if feature.kind not in per_kind or len(feature.points) == 0:
            continue
        xy = np.asarray(feature.points, dtype=np.float64)[:, :2]
        closed = feature.is_polygon or feature.kind == MapKind.CROSSWALK
        if closed and len(xy) >= 3:
            xy = np.concatenate([xy, xy[:1]])
            if feature.kind == MapKind.CROSSWALK:
                rings.append(xy)
        per_kind[feature.kind].append(xy)
    segments = tuple(_segments_of(per_kind[kind]) for kind in _CHANNEL_KINDS)
    if rings:
        longest = max(len(r) for r in rings)
        polygons = np.stack([np.concatenate([r, np.repeat(r[-1:], longest - len(r), axis=0)]) for r in rings])
    else:
        polygons = np.zeros((0, 2, 2))
    geometry = _MapGeometry(segments, polygons)
    _MAP_CACHE[scenario] = geometry
    return geometry


def _world_to_pixel(points: np.ndarray, ego_pose: np.ndarray, cfg: DataConfig) -> np.ndarray:
    """``(..., 2)`` world points to continuous (row, col) cell coordinates (cell centres at
    integers)."""
    ego_xy = world_to_ego(points, ego_pose)
    ppm = cfg.pixels_per_meter
    return np.stack([cfg.ego_row - ego_xy[..., 0] * ppm, cfg.ego_col - ego_xy[..., 1] * ppm], axis=-1)


def _draw_segments(canvas: np.ndarray, segments_px: np.ndarray) -> None:
    """Draw ``(S, 2, 2)`` pixel-coordinate segments into the ``(H, W)`` bool canvas by sampling
    each segment every half cell (vectorised over all segments)."""
    height, width = canvas.shape
    if len(segments_px) == 0:
        return
    lo = segments_px.min(axis=1)
    hi = segments_px.max(axis=1)
    # Keep segments whose bounding box overlaps the grid.
    keep = (hi[:, 0] >= -0.5) & (lo[:, 0] < height - 0.5) & (hi[:, 1] >= -0.5) & (lo[:, 1] < width - 0.5)
    seg = segments_px[keep]
    if len(seg) == 0:
        return
    start, delta = seg[:, 0], seg[:, 1] - seg[:, 0]
    length = np.hypot(delta[:, 0], delta[:, 1])
    count = np.ceil(length / _SEGMENT_SAMPLE_SPACING_CELLS).astype(np.int64) + 1
    total = int(count.sum())
    owner = np.repeat(np.arange(len(seg)), count)
    first = np.cumsum(count) - count
    local = np.arange(total) - np.repeat(first, count)
    frac = local / np.maximum(count - 1, 1)[owner]
    pts = start[owner] + frac[:, None] * delta[owner]
    rows = np.rint(pts[:, 0]).astype(np.int64)
    cols = np.rint(pts[:, 1]).astype(np.int64)
    inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    canvas[rows[inside], cols[inside]] = True


def _fill_polygons(canvas: np.ndarray, polygons_px: np.ndarray) -> None:
    """Fill ``(G, E + 1, 2)`` pixel-coordinate closed rings into the ``(H, W)`` bool canvas: a cell
    is set when its centre is inside (even-odd rule), tested only over each ring's bounding box."""
    height, width = canvas.shape
    if len(polygons_px) == 0:
        return
    lo = np.clip(np.ceil(polygons_px.min(axis=1)).astype(np.int64), 0, [height, width])
    hi = np.clip(np.floor(polygons_px.max(axis=1)).astype(np.int64) + 1, 0, [height, width])
    n_rows = np.maximum(hi[:, 0] - lo[:, 0], 0)
    n_cols = np.maximum(hi[:, 1] - lo[:, 1], 0)
    n_cells = n_rows * n_cols
    if n_cells.sum() == 0:
        return
    owner = np.repeat(np.arange(len(polygons_px)), n_cells)
    local = np.arange(int(n_cells.sum())) - np.repeat(np.cumsum(n_cells) - n_cells, n_cells)
    rows = lo[owner, 0] + local // n_cols[owner]
    cols = lo[owner, 1] + local % n_cols[owner]
    # (cells, E) edges of each cell's polygon.
    r1, c1 = polygons_px[owner, :-1, 0], polygons_px[owner, :-1, 1]
    r2, c2 = polygons_px[owner, 1:, 0], polygons_px[owner, 1:, 1]
    pr, pc = rows[:, None].astype(np.float64), cols[:, None].astype(np.float64)
    straddles = (r1 > pr) != (r2 > pr)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_cross = c1 + (pr - r1) * (c2 - c1) / (r2 - r1)
    crossings = np.count_nonzero(straddles & (pc < c_cross), axis=1)
    inside = (crossings % 2) == 1
    canvas[rows[inside], cols[inside]] = True


def rasterize_roadgraph(scenario: Scenario, ego_pose: np.ndarray, cfg: DataConfig) -> np.ndarray:
    """``(4, H, W)`` bool roadgraph channels (:data:`ROADGRAPH_CHANNELS`) around ``ego_pose``."""
    geometry = _map_geometry(scenario)
    canvases = np.zeros((len(ROADGRAPH_CHANNELS), cfg.grid_height, cfg.grid_width), dtype=bool)
    for channel, segments in enumerate(geometry.segments):
        _draw_segments(canvases[channel], _world_to_pixel(segments, ego_pose, cfg))
    _fill_polygons(canvases[3], _world_to_pixel(geometry.polygons, ego_pose, cfg))
    return canvases


# ------------------------------------------------------------------------------------------
# The sample rasteriser.
# ------------------------------------------------------------------------------------------


def _check_inputs(
    scenario: Scenario, current_index: int, ego_pose: np.ndarray, agent_rows: np.ndarray, cfg: DataConfig
) -> tuple[np.ndarray, np.ndarray]:
    if not 0 <= int(current_index) < scenario.num_steps:
        raise ValueError(
            f"current_index {current_index} is outside the log of scenario "
            f"{scenario.scenario_id} ({scenario.num_steps} steps)"
        )
    ego_pose = np.asarray(ego_pose, dtype=np.float64)
    if ego_pose.shape != (3,) or not np.all(np.isfinite(ego_pose)):
        raise ValueError(f"ego_pose must be a finite (3,) [x, y, heading], got shape {ego_pose.shape}")
    agent_rows = np.asarray(agent_rows)
    if agent_rows.ndim != 1 or agent_rows.shape[0] != cfg.num_agents:
        raise ValueError(
            f"agent_rows must have shape ({cfg.num_agents},) (cfg.num_agents of preset "
            f"{cfg.name!r}), got {agent_rows.shape}"
        )
    if not np.issubdtype(agent_rows.dtype, np.integer):
        raise ValueError(f"agent_rows must be integer track rows, got dtype {agent_rows.dtype}")
    agent_rows = agent_rows.astype(np.int64)
    if np.any((agent_rows < -1) | (agent_rows >= scenario.num_tracks)):
        raise ValueError(
            f"agent_rows must be track rows in [0, {scenario.num_tracks}) or -1 (padding), got {agent_rows.tolist()}"
        )
    if agent_rows[0] < 0:
        raise ValueError("agent_rows[0] must be the ego's track row, got -1 (padding)")
    used = agent_rows[agent_rows >= 0]
    if len(np.unique(used)) != len(used):
        raise ValueError(f"agent_rows repeats a track: {agent_rows.tolist()}")
    return ego_pose, agent_rows


def _scatter(
    num_frames: int,
    cells: int,
    frame: np.ndarray,
    lin: np.ndarray,
    inside: np.ndarray,
    extra: tuple[int, np.ndarray] | None = None,
) -> np.ndarray:
    """Binary scatter of box points: ``(num_frames, cells[, n_extra])`` bool with True where any
    in-grid point of a box of that frame falls.

    frame: ``(Q,)`` frame of each box; lin: ``(Q, P)`` flat cell index of its points; inside:
    ``(Q, P)`` in-grid flags; extra: optional ``(n_extra, (Q,) index)`` trailing axis (agent slot).
    """
    shape = (num_frames, cells) if extra is None else (num_frames, cells, extra[0])
    out = np.zeros(int(np.prod(shape)), dtype=bool)
    if len(frame):
        flat = frame[:, None] * cells + lin
        if extra is not None:
            flat = flat * extra[0] + extra[1][:, None]
        out[flat[inside]] = True
    return out.reshape(shape)


@dataclass(frozen=True)
class _StepTable:
    """The native steps every output needs, as the columns of one ``(N, S)`` table (each step
    once), and the tracks' states there.

    current: the column of the current step; history: ``(T_hist,)`` the columns of the input
    raster's offsets; occupancy: ``(T_occ,)`` the occupancy frames'; origin: ``(T_occ,)`` the
    flow origins' (frame - ``flow_interval``). states: ``(N, S, 9)`` (steps outside the log
    clipped to it); valid: ``(N, S)`` bool, False outside the log.
    """

    current: int
    history: np.ndarray
    occupancy: np.ndarray
    origin: np.ndarray
    states: np.ndarray
    valid: np.ndarray


def _step_table(scenario: Scenario, current_index: int, cfg: DataConfig) -> _StepTable:
    stride = cfg.native_stride(scenario.dt)
    num_frames, num_log_steps = cfg.num_occupancy_frames, scenario.num_steps
    hist_steps = current_index + np.asarray(cfg.raster_history, dtype=np.int64) * stride
    occ_steps = current_index + np.asarray(cfg.occupancy_frames, dtype=np.int64) * stride
    origin_steps = occ_steps - cfg.flow_interval * stride
    steps, inverse = np.unique(
        np.concatenate([[current_index], hist_steps, occ_steps, origin_steps]), return_inverse=True
    )
    in_log = (steps >= 0) & (steps < num_log_steps)
    clipped = np.clip(steps, 0, num_log_steps - 1)
    n_hist = len(hist_steps)
    return _StepTable(
        current=inverse[0],
        history=inverse[1 : 1 + n_hist],
        occupancy=inverse[1 + n_hist : 1 + n_hist + num_frames],
        origin=inverse[1 + n_hist + num_frames :],
        states=scenario.states[:, clipped],
        valid=scenario.valid[:, clipped] & in_log[None],
    )


@dataclass(frozen=True)
class _BoxPoses:
    """Every track's box at every column of the :class:`_StepTable`, in continuous ego-frame
    pixel units.

    center: ``(N, S, 2)`` (x * ppm, y * ppm); rel_heading: ``(N, S)`` heading relative to the
    ego's; half_len / half_wid: ``(N, S)`` half the box's length / width in cells; shown:
    ``(N, S)`` bool, valid and near enough to touch the grid.
    """

    center: np.ndarray
    rel_heading: np.ndarray
    half_len: np.ndarray
    half_wid: np.ndarray
    shown: np.ndarray


def _box_poses(table: _StepTable, ego_pose: np.ndarray, cfg: DataConfig) -> _BoxPoses:
    ppm = float(cfg.pixels_per_meter)
    states = table.states
    center = world_to_ego(states[..., [X, Y]], ego_pose) * ppm  # (N, S, 2)
    half_len = 0.5 * states[..., LENGTH] * ppm
    half_wid = 0.5 * states[..., WIDTH] * ppm
    # A box can touch the grid only if its centre is within half its diagonal (+1 cell) of it.
    reach = np.hypot(half_len, half_wid) + 1.0
    row_c = cfg.ego_row - center[..., 0]
    col_c = cfg.ego_col - center[..., 1]
    near = (
        (row_c > -0.5 - reach)
        & (row_c < cfg.grid_height - 0.5 + reach)
        & (col_c > -0.5 - reach)
        & (col_c < cfg.grid_width - 0.5 + reach)
    )
    return _BoxPoses(
        center=center,
        rel_heading=states[..., HEADING] - ego_pose[2],
        half_len=half_len,
        half_wid=half_wid,
        shown=table.valid & near,
    )


@dataclass(frozen=True)
class _Draws:
    """Which (track, frame) boxes each output draws, ``(N, frames)`` bool each, and the agent
    slot of every track (``(N,)``, -1 for tracks in no slot).

    history: the input raster's past occupancy (everyone but the ego); occupancy: the joint
    ground truth (occupancy types; the ego only with ``occupancy_include_ego``); instance: the
    agent slots' occupancy; flow: the flow's boxes (joint ground truth also valid at the
    origin); origin: the flow-origin occupancy.
    """

    history: np.ndarray
    occupancy: np.ndarray
    instance: np.ndarray
    flow: np.ndarray
    origin: np.ndarray
    slot_of_track: np.ndarray


def _draws(scenario: Scenario, agent_rows: np.ndarray, table: _StepTable, shown: np.ndarray, cfg: DataConfig) -> _Draws:
    num_tracks = scenario.num_tracks
    is_ego = np.zeros(num_tracks, dtype=bool)
    is_ego[int(agent_rows[0])] = True
    gt_track = np.isin(scenario.object_types, np.asarray(cfg.occupancy_types))
    if not cfg.occupancy_include_ego:
        gt_track &= ~is_ego
    slot_of_track = np.full(num_tracks, -1, dtype=np.int64)
    slot_of_track[agent_rows[agent_rows >= 0]] = np.nonzero(agent_rows >= 0)[0]
    occupancy = shown[:, table.occupancy] & gt_track[:, None]
    return _Draws(
        history=shown[:, table.history] & ~is_ego[:, None],
        occupancy=occupancy,
        instance=shown[:, table.occupancy] & (slot_of_track >= 0)[:, None],
        flow=occupancy & table.valid[:, table.origin],
        origin=shown[:, table.origin] & gt_track[:, None],
        slot_of_track=slot_of_track,
    )


@dataclass(frozen=True)
class _BoxCells:
    """The sample points of every box some output needs (M boxes, sampled once), in cells.

    box_id: ``(N, S)`` int64 the box's index, -1 where none is needed; rows / cols: ``(M, P)``
    int32 cell of each point (unbounded); inside: ``(M, P)`` bool, the cell is in the grid;
    lin: ``(M, P)`` flat cell index ``row * W + col``.
    """

    box_id: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    inside: np.ndarray
    lin: np.ndarray

    def select(self, mask: np.ndarray, frame_columns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(box ids, frame index, track)`` of the boxes ``mask (N, frames)`` selects, the frames
        being the table columns ``frame_columns``."""
        track_idx, k = np.nonzero(mask)
        return self.box_id[track_idx, frame_columns[k]], k, track_idx


def _box_cells(table: _StepTable, poses: _BoxPoses, draws: _Draws, cfg: DataConfig) -> _BoxCells:
    """Sample every box some output draws, once (float32, as Waymo's renderer)."""
    need = np.zeros_like(table.valid)
    for mask, cols in (
        (draws.history, table.history),
        (draws.occupancy | draws.instance, table.occupancy),
        (draws.origin | draws.flow, table.origin),
    ):
        track_idx, k = np.nonzero(mask)
        need[track_idx, cols[k]] = True
    box_id = np.full(need.shape, -1, dtype=np.int64)
    box_id[need] = np.arange(int(need.sum()))

    u_len, u_wid = _unit_box_grid(cfg.box_points_length, cfg.box_points_width)
    u_len, u_wid = u_len.astype(np.float32), u_wid.astype(np.float32)
    c = poses.center[need].astype(np.float32)
    cos = np.cos(poses.rel_heading[need]).astype(np.float32)[:, None]
    sin = np.sin(poses.rel_heading[need]).astype(np.float32)[:, None]
    along = (2.0 * poses.half_len[need]).astype(np.float32)[:, None] * u_len[None]
    across = (2.0 * poses.half_wid[need]).astype(np.float32)[:, None] * u_wid[None]
    rows = (cfg.ego_row - np.rint(c[:, 0:1] + cos * along - sin * across)).astype(np.int32)
    cols = (cfg.ego_col - np.rint(c[:, 1:2] + sin * along + cos * across)).astype(np.int32)
    inside = (rows.view(np.uint32) < cfg.grid_height) & (cols.view(np.uint32) < cfg.grid_width)
    return _BoxCells(box_id=box_id, rows=rows, cols=cols, inside=inside, lin=rows * cfg.grid_width + cols)


def _occupancy(
    cells: _BoxCells,
    mask: np.ndarray,
    frame_columns: np.ndarray,
    num_cells: int,
    extra_slots: int | None = None,
    slot_of_track: np.ndarray | None = None,
) -> np.ndarray:
    """``(frames, cells[, extra_slots])`` bool occupancy of the boxes ``mask`` selects (per agent
    slot with ``extra_slots``)."""
    ids, k, track_idx = cells.select(mask, frame_columns)
    extra = None if extra_slots is None else (extra_slots, slot_of_track[track_idx])
    return _scatter(len(frame_columns), num_cells, k, cells.lin[ids], cells.inside[ids], extra)


def _joint_occupancy(
    cells: _BoxCells, table: _StepTable, draws: _Draws, num_cells: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(observed, occluded)``, each ``(T_occ, cells)`` bool: the joint ground truth split by
    validity at the current step."""
    ids, k, track_idx = cells.select(draws.occupancy, table.occupancy)
    obs = table.valid[track_idx, table.current]
    occl = ~obs
    frames = len(table.occupancy)
    return (
        _scatter(frames, num_cells, k[obs], cells.lin[ids[obs]], cells.inside[ids[obs]]),
        _scatter(frames, num_cells, k[occl], cells.lin[ids[occl]], cells.inside[ids[occl]]),
    )


def _backward_flow(cells: _BoxCells, table: _StepTable, draws: _Draws, num_cells: int) -> np.ndarray:
    """``(T_occ * cells, 2)`` float32 backward flow (d_col, d_row), averaged over the points in
    each cell."""
    num_frames = len(table.occupancy)
    track_idx, k = np.nonzero(draws.flow)
    ids_t = cells.box_id[track_idx, table.occupancy[k]]
    ids_o = cells.box_id[track_idx, table.origin[k]]
    flow = np.zeros((num_frames * num_cells, 2), dtype=np.float32)
    if len(k):
        point_inside = cells.inside[ids_t]
        flat = (k[:, None] * num_cells + cells.lin[ids_t])[point_inside]
        d_col = (cells.cols[ids_o] - cells.cols[ids_t])[point_inside]
        d_row = (cells.rows[ids_o] - cells.rows[ids_t])[point_inside]
        count = np.bincount(flat, minlength=num_frames * num_cells)
        hit = count > 0
        denom = count[hit]
        flow[hit, 0] = np.bincount(flat, weights=d_col, minlength=num_frames * num_cells)[hit] / denom
        flow[hit, 1] = np.bincount(flat, weights=d_row, minlength=num_frames * num_cells)[hit] / denom
    return flow


def rasterize_sample(
    scenario: Scenario, current_index: int, ego_pose: np.ndarray, agent_rows: np.ndarray, cfg: DataConfig
) -> dict[str, np.ndarray]:
    """Every BEV raster of one sample (the raster fields of :class:`hpp.data.batch.HPPSample`).

    Args:
        scenario: the recorded scenario.
        current_index: the current step in the scenario's native timeline.
        ego_pose: ``(3,)`` the ego's world [x, y, heading] defining the grid (usually its state at
            ``current_index``).
        agent_rows: ``(N_A,)`` int track rows of the agent slots, -1 for padding; slot 0 is the
            ego (its track is left out of the input raster and, unless
            ``cfg.occupancy_include_ego``, of the joint ground truth).
        cfg: the preset.

    Returns:
        ``bev_raster`` ``(C_bev, H, W)`` float32 (channels: :func:`BEV_CHANNEL_NAMES`),
        ``occ_agents`` ``(T_occ, H, W, N_A)`` bool (instance occupancy of each slot, the ego's
        included, padding all False), ``occ_observed`` / ``occ_occluded`` ``(T_occ, H, W)`` bool,
        ``flow`` ``(T_occ, H, W, 2)`` float32 (d_col, d_row) cells, ``flow_origin_occupancy``
        ``(T_occ, H, W)`` bool. See the module docstring for the definitions.

    Raises:
        ValueError: malformed inputs (wrong ``agent_rows`` length, rows out of range, a padded
            ego slot, a bad ``ego_pose`` or ``current_index``).
    """
    ego_pose, agent_rows = _check_inputs(scenario, current_index, ego_pose, agent_rows, cfg)
    height, width, cells = cfg.grid_height, cfg.grid_width, cfg.grid_height * cfg.grid_width
    num_frames = cfg.num_occupancy_frames
    table = _step_table(scenario, current_index, cfg)
    poses = _box_poses(table, ego_pose, cfg)
    draws = _draws(scenario, agent_rows, table, poses.shown, cfg)
    boxes = _box_cells(table, poses, draws, cfg)

    past = _occupancy(boxes, draws.history, table.history, cells)
    occ_observed, occ_occluded = _joint_occupancy(boxes, table, draws, cells)
    occ_agents = _occupancy(boxes, draws.instance, table.occupancy, cells, cfg.num_agents, draws.slot_of_track)
    flow_origin = _occupancy(boxes, draws.origin, table.origin, cells)  # observed + occluded at the origin
    flow = _backward_flow(boxes, table, draws, cells)

    bev = np.empty((bev_channels(cfg), height, width), dtype=np.float32)
    bev[: len(table.history)] = past.reshape(-1, height, width)
    bev[len(table.history) :] = rasterize_roadgraph(scenario, ego_pose, cfg)
    return {
        "bev_raster": bev,
        "occ_agents": occ_agents.reshape(num_frames, height, width, cfg.num_agents),
        "occ_observed": occ_observed.reshape(num_frames, height, width),
        "occ_occluded": occ_occluded.reshape(num_frames, height, width),
        "flow": flow.reshape(num_frames, height, width, 2),
        "flow_origin_occupancy": flow_origin.reshape(num_frames, height, width),
    }

"""A (scenario, current step, ego track) → :class:`hpp.data.batch.HPPSample` (paper Sec. III-A/B).

Everything is expressed in the **ego frame at the current step**: origin at the ego's position,
+x along its heading, +y to its left (see :func:`world_to_ego` and friends).

Time: the preset's ``step_stride`` assumes a 10 Hz native log. A scenario logged at another rate
(the two nuScenes trainval scenes are 2 Hz) is subsampled by ``native_stride(scenario, cfg) =
max(1, round(cfg.dt / scenario.dt))`` native steps, so one subsampled step is always ``cfg.dt``
seconds. History step ``k`` (0 … T_h-1, the last one is the current step) is native step
``current_index - (T_h-1-k) * stride``; future step ``k`` (1 … T_f) is ``current_index + k * stride``.
Steps before the log's start or after its end are invalid (mask False, values zero).

Agents (``N_A`` slots): slot 0 is the ego; then the scenario's ``tracks_to_predict`` that are
valid at the current step, nearest first; then every other track valid now, nearest first;
the rest is padding. ``agent_predict`` is True for ``tracks_to_predict`` rows (the ego too when it
is one of them); a scenario without ``tracks_to_predict`` (ScenarioNet files of other datasets,
most WOMD-derived caches) marks every valid non-ego agent. Agent type one-hot: UNSET and OTHER
both count as ``is_other``.

Map (``N_M`` polylines of ``P`` points): lanes, road lines, road edges, crosswalks, speed bumps,
driveways and features of unknown kind (type ``UNKNOWN``); stop signs are not polylines and are
left out. Polygons become closed polylines. Each feature is split into ``ceil(L / segment)``
equal pieces (``segment = cfg.polyline_segment_m``) and every piece resampled to ``P`` points
evenly spaced by arc length (all ``P`` valid, however few points the piece had); a single-point
feature repeats its point and marks only point 0 valid. Pieces whose nearest point is farther
than ``cfg.map_radius_m`` from the ego are dropped, the others sorted nearest first. The
splitting/resampling only depends on the scenario and is cached per scenario object
(:func:`map_pieces`), so many samples of one scenario pay it once.

BEV rasters come from :func:`hpp.data.raster.rasterize_sample`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hpp.config import DataConfig
from hpp.data import raster as _raster
from hpp.data.batch import AGENT_FEATURES, MAP_TYPES, HPPSample

# Re-exported: the ego-frame, time and signal helpers this module's callers have always used.
from hpp.data.geometry import (  # noqa: F401
    ego_pose_of,
    ego_to_world,
    future_steps_of,
    heading_ego_to_world,
    heading_world_to_ego,
    history_steps_of,
    native_stride,
    rotate_ego_to_world,
    rotate_world_to_ego,
    world_to_ego,
    wrap_angle,
)
from hpp.data.lights import LIGHT_GROUP, LIGHT_STOP, light_columns, light_groups_at  # noqa: F401
from hpp.data.route import build_route
from hpp.data.scenario import (  # noqa: F401
    HEADING,
    HEIGHT,
    LENGTH,
    MPH_TO_MPS,
    VX,
    VY,
    WIDTH,
    MapKind,
    ObjectType,
    Scenario,
    scenario_cache,
)
from hpp.errors import ScenarioContentError

# Ego-frame geometry and time indexing live in hpp.data.geometry (re-exported here).


def _gather_steps(scenario: Scenario, rows: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States ``(len(rows), len(steps), 9)`` and validity for rows (-1 = pad) at native steps
    (out of range = invalid); invalid entries are zero."""
    in_range = (steps >= 0) & (steps < scenario.num_steps)
    safe_steps = np.clip(steps, 0, scenario.num_steps - 1)
    safe_rows = np.maximum(rows, 0)
    states = scenario.states[safe_rows[:, None], safe_steps[None, :]]
    valid = scenario.valid[safe_rows[:, None], safe_steps[None, :]] & in_range[None, :] & (rows >= 0)[:, None]
    states = np.where(valid[..., None], states, 0.0)
    return states, valid


# --------------------------------------------------------------------------------------------
# Agents
# --------------------------------------------------------------------------------------------

_TYPE_ONE_HOT = np.zeros((len(ObjectType), 4), np.float32)
_TYPE_ONE_HOT[ObjectType.VEHICLE, 0] = 1.0
_TYPE_ONE_HOT[ObjectType.PEDESTRIAN, 1] = 1.0
_TYPE_ONE_HOT[ObjectType.CYCLIST, 2] = 1.0
_TYPE_ONE_HOT[ObjectType.OTHER, 3] = 1.0
_TYPE_ONE_HOT[ObjectType.UNSET, 3] = 1.0
assert len(AGENT_FEATURES) == 13


def select_agents(
    scenario: Scenario, current_index: int, ego_row: int, num_agents: int
) -> tuple[np.ndarray, np.ndarray]:
    """Agent rows ``(N_A,)`` (-1 = pad; slot 0 = ego) and ``agent_predict`` ``(N_A,)``.

    Ordering and ``agent_predict``: see the module docstring.
    """
    valid_now = scenario.valid[:, current_index].copy()
    valid_now[ego_row] = False
    ego_xy = scenario.states[ego_row, current_index, :2]
    dist = np.hypot(*(scenario.states[:, current_index, :2] - ego_xy).T)
    ttp = np.zeros(scenario.num_tracks, bool)
    if len(scenario.tracks_to_predict):
        ttp[scenario.tracks_to_predict] = True
    candidates = np.flatnonzero(valid_now)
    # Sort: tracks_to_predict first, then by distance (stable on row for ties).
    order = np.lexsort((candidates, dist[candidates], ~ttp[candidates]))
    chosen = candidates[order][: num_agents - 1]
    rows = np.full(num_agents, -1, np.int64)
    rows[0] = ego_row
    rows[1 : 1 + len(chosen)] = chosen
    predict = np.zeros(num_agents, bool)
    if ttp.any():
        predict[rows >= 0] = ttp[rows[rows >= 0]]
    else:
        predict[1 : 1 + len(chosen)] = True
    return rows, predict


def agent_features(
    scenario: Scenario, current_index: int, rows: np.ndarray, ego_pose: np.ndarray, cfg: DataConfig, stride: int
) -> dict[str, np.ndarray]:
    """History, future and type arrays of the chosen agent rows."""
    hist_steps = history_steps_of(current_index, stride, cfg)
    states, valid = _gather_steps(scenario, rows, hist_steps)
    xy = world_to_ego(states[..., :2], ego_pose)
    heading = states[..., HEADING] - ego_pose[2]
    vel = rotate_world_to_ego(states[..., VX : VY + 1], ego_pose)
    types = np.where(rows >= 0, scenario.object_types[np.maximum(rows, 0)], 0).astype(np.int64)
    history = np.concatenate(
        [
            xy,
            np.cos(heading)[..., None],
            np.sin(heading)[..., None],
            vel,
            states[..., LENGTH : LENGTH + 1],
            states[..., WIDTH : WIDTH + 1],
            states[..., HEIGHT : HEIGHT + 1],
            np.broadcast_to(_TYPE_ONE_HOT[types][:, None, :], xy.shape[:2] + (4,)),
        ],
        axis=-1,
    )
    history = np.where(valid[..., None], history, 0.0).astype(np.float32)

    fut_steps = future_steps_of(current_index, stride, cfg.future_steps)
    fstates, fvalid = _gather_steps(scenario, rows, fut_steps)
    future = np.concatenate(
        [
            world_to_ego(fstates[..., :2], ego_pose),
            wrap_angle(fstates[..., HEADING] - ego_pose[2])[..., None],
            rotate_world_to_ego(fstates[..., VX : VY + 1], ego_pose),
        ],
        axis=-1,
    )
    future = np.where(fvalid[..., None], future, 0.0).astype(np.float32)
    agent_valid = valid[:, -1].copy()
    return {
        "agent_history": history,
        "agent_history_valid": valid,
        "agent_valid": agent_valid,
        "agent_type": np.where(agent_valid, types, 0).astype(np.int64),
        "agent_future": future,
        "agent_future_valid": fvalid,
    }


# --------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------

_MAP_TYPE_INDEX = {name: i for i, name in enumerate(MAP_TYPES)}
_ROAD_LINE_TYPES = {
    "ROAD_LINE_BROKEN_SINGLE_WHITE": "ROAD_LINE_BROKEN_WHITE",
    "ROAD_LINE_SOLID_SINGLE_WHITE": "ROAD_LINE_SOLID_WHITE",
    "ROAD_LINE_SOLID_DOUBLE_WHITE": "ROAD_LINE_SOLID_WHITE",
    "ROAD_LINE_BROKEN_SINGLE_YELLOW": "ROAD_LINE_BROKEN_YELLOW",
    "ROAD_LINE_BROKEN_DOUBLE_YELLOW": "ROAD_LINE_BROKEN_YELLOW",
    "ROAD_LINE_SOLID_SINGLE_YELLOW": "ROAD_LINE_SOLID_YELLOW",
    "ROAD_LINE_SOLID_DOUBLE_YELLOW": "ROAD_LINE_SOLID_YELLOW",
    "ROAD_LINE_PASSING_DOUBLE_YELLOW": "ROAD_LINE_SOLID_YELLOW",
    "ROAD_LINE_UNKNOWN": "ROAD_LINE_UNKNOWN",
    "UNKNOWN_LINE": "ROAD_LINE_UNKNOWN",
}
#: Map kinds that become polylines.
MAP_POLYLINE_KINDS = (
    MapKind.LANE,
    MapKind.ROAD_LINE,
    MapKind.ROAD_EDGE,
    MapKind.CROSSWALK,
    MapKind.SPEED_BUMP,
    MapKind.DRIVEWAY,
    MapKind.UNKNOWN,
)


def map_type_index(kind: MapKind, type_name: str) -> int:
    """Index into :data:`MAP_TYPES` of a WOMD/ScenarioNet map type name."""
    if kind == MapKind.LANE:
        name = type_name if type_name in ("LANE_FREEWAY", "LANE_SURFACE_STREET", "LANE_BIKE_LANE") else "LANE_UNKNOWN"
    elif kind == MapKind.ROAD_LINE:
        name = _ROAD_LINE_TYPES.get(type_name, "ROAD_LINE_UNKNOWN")
    elif kind == MapKind.ROAD_EDGE:
        name = type_name if type_name in ("ROAD_EDGE_BOUNDARY", "ROAD_EDGE_MEDIAN") else "ROAD_EDGE_UNKNOWN"
    else:
        name = {MapKind.CROSSWALK: "CROSSWALK", MapKind.SPEED_BUMP: "SPEED_BUMP", MapKind.DRIVEWAY: "DRIVEWAY"}.get(
            kind, "UNKNOWN"
        )
    return _MAP_TYPE_INDEX[name]


def resample_polylines(
    polylines: list[np.ndarray], segment_m: float, num_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split polylines into equal pieces of at most ``segment_m`` and resample each to
    ``num_points`` points evenly by arc length — vectorised over all polylines.

    Returns ``points (M, P, 2)``, ``point_valid (M, P)`` and ``source (M,)`` (index of the
    polyline each piece came from). Single-point (zero-length) polylines give one piece that
    repeats the point with only point 0 valid.
    """
    if not polylines:
        return np.zeros((0, num_points, 2)), np.zeros((0, num_points), bool), np.zeros(0, np.int64)
    counts = np.array([len(p) for p in polylines])
    pts = np.concatenate(polylines, axis=0)[:, :2]
    poly_of_point = np.repeat(np.arange(len(polylines)), counts)
    first = np.zeros(len(pts), bool)
    first[np.cumsum(counts) - counts] = True
    seg = np.zeros(len(pts))
    seg[1:] = np.hypot(*(pts[1:] - pts[:-1]).T)
    seg[first] = 0.0
    # Drop repeated points (zero-length segments) so arc length is strictly increasing.
    keep = first | (seg > 1e-6)
    pts, poly_of_point, seg, first = pts[keep], poly_of_point[keep], seg[keep], first[keep]
    counts = np.bincount(poly_of_point, minlength=len(polylines))
    lengths = np.bincount(poly_of_point, weights=seg, minlength=len(polylines))
    gap = 1.0
    offsets = np.concatenate([[0.0], np.cumsum(lengths + gap)[:-1]])
    csum = np.cumsum(seg)
    start = np.flatnonzero(first)
    xp = offsets[poly_of_point] + csum - csum[start][poly_of_point]  # global arc position
    n_pieces = np.maximum(1, np.ceil(lengths / segment_m - 1e-9)).astype(np.int64)
    source = np.repeat(np.arange(len(polylines)), n_pieces)
    piece_idx = np.arange(len(source)) - np.repeat(np.cumsum(n_pieces) - n_pieces, n_pieces)
    piece_len = (lengths / n_pieces)[source]
    frac = np.linspace(0.0, 1.0, num_points)
    local = (piece_idx[:, None] + frac[None, :]) * piece_len[:, None]
    query = offsets[source][:, None] + local
    out = np.stack([np.interp(query, xp, pts[:, 0]), np.interp(query, xp, pts[:, 1])], axis=-1)
    point_valid = np.ones(query.shape, bool)
    single = lengths[source] <= 1e-6
    point_valid[single, 1:] = False
    out[single] = out[single][:, :1]
    return out, point_valid, source


def polyline_tangents(points: np.ndarray, point_valid: np.ndarray) -> np.ndarray:
    """Unit direction to the next point ``(..., P, 2)`` (last point: the previous direction;
    zero for zero-length pieces)."""
    diff = np.zeros_like(points)
    diff[..., :-1, :] = points[..., 1:, :] - points[..., :-1, :]
    diff[..., -1, :] = diff[..., -2, :] if points.shape[-2] > 1 else 0.0
    norm = np.linalg.norm(diff, axis=-1, keepdims=True)
    tangent = np.divide(diff, norm, out=np.zeros_like(diff), where=norm > 1e-9)
    return np.where(point_valid[..., None], tangent, 0.0)


@dataclass(frozen=True)
class MapPieces:
    """A scenario's map split and resampled (world frame), see :func:`map_pieces`."""

    points: np.ndarray  # (M, P, 2) float64
    point_valid: np.ndarray  # (M, P) bool
    tangents: np.ndarray  # (M, P, 2) float64 unit
    types: np.ndarray  # (M,) int64 MAP_TYPES index
    speed_limit: np.ndarray  # (M,) float32 m/s, 0 unknown
    light_column: np.ndarray  # (M,) int64 traffic-light column, -1 none
    feature: np.ndarray  # (M,) int64 index into scenario.map_features


def map_pieces(scenario: Scenario, segment_m: float, num_points: int) -> MapPieces:
    """The scenario's map polylines split at ``segment_m`` and resampled to ``num_points``
    points (cached per scenario object)."""
    cache = scenario_cache(scenario)
    key = ("map_pieces", float(segment_m), int(num_points))
    if key in cache:
        return cache[key]
    columns = light_columns(scenario)
    polylines, types, speeds, lights, feature_index = [], [], [], [], []
    for index, feature in enumerate(scenario.map_features):
        if feature.kind not in MAP_POLYLINE_KINDS or len(feature.points) == 0:
            continue
        pts = feature.points[:, :2]
        if feature.is_polygon and len(pts) > 2:
            pts = np.concatenate([pts, pts[:1]], axis=0)
        polylines.append(pts)
        types.append(map_type_index(feature.kind, feature.type))
        speed = feature.speed_limit_mph
        speeds.append(speed * MPH_TO_MPS if np.isfinite(speed) and speed > 0 else 0.0)
        lights.append(columns.get(feature.id, -1) if feature.kind == MapKind.LANE else -1)
        feature_index.append(index)
    points, point_valid, source = resample_polylines(polylines, segment_m, num_points)
    pieces = MapPieces(
        points=points,
        point_valid=point_valid,
        tangents=polyline_tangents(points, point_valid),
        types=np.asarray(types, np.int64)[source],
        speed_limit=np.asarray(speeds, np.float32)[source],
        light_column=np.asarray(lights, np.int64)[source],
        feature=np.asarray(feature_index, np.int64)[source],
    )
    cache[key] = pieces
    return pieces


def map_features_of(
    scenario: Scenario, current_index: int, ego_pose: np.ndarray, cfg: DataConfig
) -> dict[str, np.ndarray]:
    """The ``map_*`` fields of a sample."""
    pieces = map_pieces(scenario, cfg.polyline_segment_m, cfg.points_per_polyline)
    n_m, p = cfg.num_map_polylines, cfg.points_per_polyline
    out = {
        "map_points": np.zeros((n_m, p, 4), np.float32),
        "map_point_valid": np.zeros((n_m, p), bool),
        "map_valid": np.zeros(n_m, bool),
        "map_type": np.zeros(n_m, np.int64),
        "map_traffic_light": np.zeros(n_m, np.int64),
        "map_speed_limit": np.zeros(n_m, np.float32),
    }
    if len(pieces.points) == 0:
        return out
    d = np.hypot(pieces.points[..., 0] - ego_pose[0], pieces.points[..., 1] - ego_pose[1])
    d = np.where(pieces.point_valid, d, np.inf).min(axis=1)
    near = np.flatnonzero(d <= cfg.map_radius_m)
    if len(near) > n_m:
        near = near[np.argpartition(d[near], n_m - 1)[:n_m]]
    near = near[np.lexsort((near, d[near]))]
    k = len(near)
    valid = pieces.point_valid[near]
    xy = world_to_ego(pieces.points[near], ego_pose)
    tangent = rotate_world_to_ego(pieces.tangents[near], ego_pose)
    out["map_points"][:k] = np.where(valid[..., None], np.concatenate([xy, tangent], axis=-1), 0.0)
    out["map_point_valid"][:k] = valid
    out["map_valid"][:k] = True
    out["map_type"][:k] = pieces.types[near]
    out["map_speed_limit"][:k] = pieces.speed_limit[near]
    groups = light_groups_at(scenario, current_index)
    columns = pieces.light_column[near]
    if len(groups):
        out["map_traffic_light"][:k] = np.where(columns >= 0, groups[np.maximum(columns, 0)], 0)
    return out


# --------------------------------------------------------------------------------------------
# Rasters
# --------------------------------------------------------------------------------------------


def zero_rasters(cfg: DataConfig) -> dict[str, np.ndarray]:
    """All-zero raster fields of the right shapes (``build_sample_with_info(rasters=False)``)."""
    t, h, w, n = cfg.num_occupancy_frames, cfg.grid_height, cfg.grid_width, cfg.num_agents
    return {
        "bev_raster": np.zeros((_raster.bev_channels(cfg), h, w), np.float32),
        "occ_agents": np.zeros((t, h, w, n), bool),
        "occ_observed": np.zeros((t, h, w), bool),
        "occ_occluded": np.zeros((t, h, w), bool),
        "flow": np.zeros((t, h, w, 2), np.float32),
        "flow_origin_occupancy": np.zeros((t, h, w), bool),
    }


# --------------------------------------------------------------------------------------------
# Sample
# --------------------------------------------------------------------------------------------


def build_sample_with_info(
    scenario: Scenario, current_index: int, ego_row: int, cfg: DataConfig, rasters: bool = True
) -> tuple[HPPSample, dict[str, Any]]:
    """:func:`build_sample` plus bookkeeping (``route_source``, see :mod:`hpp.data.route`).

    ``rasters=False`` leaves the raster fields as zeros (for tests/benchmarks of the vector part).
    """

    current_index, ego_row = int(current_index), int(ego_row)
    if not 0 <= current_index < scenario.num_steps:
        raise ScenarioContentError(
            f"current index {current_index} outside 0..{scenario.num_steps - 1}", path=scenario.source
        )
    if not 0 <= ego_row < scenario.num_tracks or not scenario.valid[ego_row, current_index]:
        raise ScenarioContentError(
            f"ego track row {ego_row} is not valid at step {current_index} (scenario {scenario.scenario_id})",
            path=scenario.source,
        )
    stride = native_stride(scenario, cfg)
    ego_pose = ego_pose_of(scenario, current_index, ego_row)
    rows, predict = select_agents(scenario, current_index, ego_row, cfg.num_agents)
    fields: dict[str, Any] = agent_features(scenario, current_index, rows, ego_pose, cfg, stride)
    fields["agent_predict"] = predict & fields["agent_valid"]
    fields["agent_track_index"] = rows
    fields.update(map_features_of(scenario, current_index, ego_pose, cfg))
    route = build_route(scenario, current_index, ego_row, cfg)
    fields.update(route.sample_fields())
    if rasters:
        fields.update(_raster.rasterize_sample(scenario, current_index, ego_pose, rows, cfg))
    else:
        fields.update(zero_rasters(cfg))
    fields["ego_pose"] = ego_pose
    fields["current_index"] = np.asarray(current_index, np.int64)
    sample = HPPSample(scenario_id=str(scenario.scenario_id), **fields)
    return sample, {"route_source": route.source}


def build_sample(scenario: Scenario, current_index: int, ego_row: int, cfg: DataConfig) -> HPPSample:
    """One HPP sample in the ego frame of track ``ego_row`` at native step ``current_index``.

    Raises :class:`~hpp.errors.ScenarioContentError` (naming ``scenario.source``) if the ego is
    not valid at ``current_index``. Partial history/future is fine (masked).
    """
    return build_sample_with_info(scenario, current_index, ego_row, cfg)[0]

"""Typed samples and batches: the one contract between the data layer and the network.

A sample is one (scenario, current step, ego track) in the ego frame at the current step
(origin at the ego, +x along its heading, +y to its left). Agent slot 0 is always the ego.
:class:`HPPSample` holds numpy arrays without the batch axis; :func:`collate` stacks samples
into an :class:`HPPBatch` of torch tensors with a leading ``B``. Shapes below are the batch's.

Padding is explicit: every padded agent, polyline, point or step has its mask False and its
values zero.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Sequence

import numpy as np
import torch

#: Columns of ``agent_history`` (per step).
AGENT_FEATURES = ("x", "y", "cos_heading", "sin_heading", "vx", "vy", "length", "width", "height",
                  "is_vehicle", "is_pedestrian", "is_cyclist", "is_other")
#: Columns of ``agent_future``.
FUTURE_FEATURES = ("x", "y", "heading", "vx", "vy")


def feature_columns(*names: str, features: tuple[str, ...] = AGENT_FEATURES) -> slice:
    """The slice of the consecutive columns ``names`` of ``features`` (the layout is defined
    once, by the tuples above; code slices by name, never by number)."""
    first = features.index(names[0])
    if tuple(features[first:first + len(names)]) != names:
        raise ValueError(f"{names} are not consecutive columns of {features}")
    return slice(first, first + len(names))


#: Named column groups of ``agent_history``.
AGENT_XY = feature_columns("x", "y")
AGENT_POSE = feature_columns("x", "y", "cos_heading", "sin_heading")
AGENT_VELOCITY = feature_columns("vx", "vy")
AGENT_SIZE = feature_columns("length", "width")
#: Columns of ``map_points`` (per point; the tangent is the unit direction to the next point).
MAP_POINT_FEATURES = ("x", "y", "tangent_cos", "tangent_sin")
#: Values of ``map_type``.
MAP_TYPES = ("LANE_FREEWAY", "LANE_SURFACE_STREET", "LANE_BIKE_LANE", "LANE_UNKNOWN",
             "ROAD_LINE_BROKEN_WHITE", "ROAD_LINE_SOLID_WHITE", "ROAD_LINE_BROKEN_YELLOW",
             "ROAD_LINE_SOLID_YELLOW", "ROAD_LINE_UNKNOWN", "ROAD_EDGE_BOUNDARY", "ROAD_EDGE_MEDIAN",
             "ROAD_EDGE_UNKNOWN", "CROSSWALK", "SPEED_BUMP", "DRIVEWAY", "UNKNOWN")
#: Values of ``map_traffic_light`` / ``ego_traffic_light``: coarse signal state.
TRAFFIC_LIGHT_STATES = ("NONE_OR_UNKNOWN", "STOP", "CAUTION", "GO")
#: Columns of ``route``.
ROUTE_FEATURES = ("x", "y", "heading", "curvature", "s")
#: Columns of ``ego_status``.
EGO_STATUS_FEATURES = ("vx", "vy", "speed", "acceleration", "yaw_rate")
#: Values of ``agent_type`` (WOMD ObjectType).
NUM_AGENT_TYPES = 5


@dataclass
class HPPBatch:
    """A batch of HPP samples (``B`` samples; sizes from the preset's :class:`DataConfig`).

    Agents (slot 0 = ego; others nearest first, tracks_to_predict first when present):
        agent_history: ``(B, N_A, T_h, 13)`` float32, see :data:`AGENT_FEATURES`.
        agent_history_valid: ``(B, N_A, T_h)`` bool.
        agent_valid: ``(B, N_A)`` bool, slot holds an agent valid at the current step.
        agent_type: ``(B, N_A)`` int64 ObjectType (0 for padding).
        agent_predict: ``(B, N_A)`` bool, the benchmark asks for this agent's prediction.
        agent_track_index: ``(B, N_A)`` int64 row in the scenario's tracks, -1 for padding.
        agent_future: ``(B, N_A, T_f, 5)`` float32, see :data:`FUTURE_FEATURES`.
        agent_future_valid: ``(B, N_A, T_f)`` bool.
    Map (nearest first):
        map_points: ``(B, N_M, P, 4)`` float32, see :data:`MAP_POINT_FEATURES`.
        map_point_valid: ``(B, N_M, P)`` bool.
        map_valid: ``(B, N_M)`` bool.
        map_type: ``(B, N_M)`` int64 index into :data:`MAP_TYPES`.
        map_traffic_light: ``(B, N_M)`` int64 index into :data:`TRAFFIC_LIGHT_STATES` at the
            current step (lanes only).
        map_speed_limit: ``(B, N_M)`` float32 m/s, 0 where unknown.
    Plan context:
        route: ``(B, R, 5)`` float32 reference route ahead of the ego, see :data:`ROUTE_FEATURES`
            (``s`` is arc length from the point nearest the ego).
        route_valid: ``(B, R)`` bool.
        route_speed_limit: ``(B, R)`` float32 m/s, 0 where unknown.
        route_stop_s: ``(B,)`` float32 arc length of the first red-light stop line on the route.
        route_stop_valid: ``(B,)`` bool, there is such a stop line.
        goal: ``(B, 2)`` float32 the ego's logged position at the end of the plan horizon
            (last valid one).
        ego_status: ``(B, 5)`` float32, see :data:`EGO_STATUS_FEATURES`.
        ego_traffic_light: ``(B,)`` int64 signal state of the ego's current lane.
    BEV rasters (grid convention in :mod:`hpp.config`):
        bev_raster: ``(B, C_bev, H, W)`` float32 visual input: past occupancy at the preset's
            ``raster_history`` offsets, then roadgraph channels.
        occ_agents: ``(B, T_occ, H, W, N_A)`` bool per-agent (instance) future occupancy of the
            N_A agent slots at the occupancy frames.
        occ_observed: ``(B, T_occ, H, W)`` bool joint future occupancy of all agents of the
            occupancy types valid at the current step.
        occ_occluded: ``(B, T_occ, H, W)`` bool the same for agents not valid now but later.
        flow: ``(B, T_occ, H, W, 2)`` float32 backward flow (d_col, d_row) in grid cells, stored
            at the later frame's pixel.
        flow_origin_occupancy: ``(B, T_occ, H, W)`` bool all-agent occupancy at each flow
            frame's origin (frame k-1; the current step for k = 0).
    Bookkeeping:
        ego_pose: ``(B, 3)`` float64 ego [x, y, heading] in the world frame (to undo the
            ego-frame transform).
        current_index: ``(B,)`` int64 current step in the scenario's native timeline.
        scenario_id: list of B scenario ids.
    """
    agent_history: torch.Tensor
    agent_history_valid: torch.Tensor
    agent_valid: torch.Tensor
    agent_type: torch.Tensor
    agent_predict: torch.Tensor
    agent_track_index: torch.Tensor
    agent_future: torch.Tensor
    agent_future_valid: torch.Tensor
    map_points: torch.Tensor
    map_point_valid: torch.Tensor
    map_valid: torch.Tensor
    map_type: torch.Tensor
    map_traffic_light: torch.Tensor
    map_speed_limit: torch.Tensor
    route: torch.Tensor
    route_valid: torch.Tensor
    route_speed_limit: torch.Tensor
    route_stop_s: torch.Tensor
    route_stop_valid: torch.Tensor
    goal: torch.Tensor
    ego_status: torch.Tensor
    ego_traffic_light: torch.Tensor
    bev_raster: torch.Tensor
    occ_agents: torch.Tensor
    occ_observed: torch.Tensor
    occ_occluded: torch.Tensor
    flow: torch.Tensor
    flow_origin_occupancy: torch.Tensor
    ego_pose: torch.Tensor
    current_index: torch.Tensor
    scenario_id: list[str]

    @property
    def batch_size(self) -> int:
        return int(self.agent_history.shape[0])

    def tensor_fields(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)
                if isinstance(getattr(self, f.name), torch.Tensor)}

    def to(self, device: torch.device | str, non_blocking: bool = False) -> "HPPBatch":
        """A copy with every tensor on ``device``."""
        moved: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        for name, value in self.tensor_fields().items():
            moved[name] = value.to(device, non_blocking=non_blocking)
        return HPPBatch(**moved)

    def pin_memory(self) -> "HPPBatch":
        """Called by ``DataLoader(pin_memory=True)``."""
        moved: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        for name, value in self.tensor_fields().items():
            moved[name] = value.pin_memory()
        return HPPBatch(**moved)


@dataclass
class HPPSample:
    """One sample: the fields of :class:`HPPBatch` as numpy arrays without the batch axis
    (``scenario_id`` is a str)."""
    agent_history: np.ndarray
    agent_history_valid: np.ndarray
    agent_valid: np.ndarray
    agent_type: np.ndarray
    agent_predict: np.ndarray
    agent_track_index: np.ndarray
    agent_future: np.ndarray
    agent_future_valid: np.ndarray
    map_points: np.ndarray
    map_point_valid: np.ndarray
    map_valid: np.ndarray
    map_type: np.ndarray
    map_traffic_light: np.ndarray
    map_speed_limit: np.ndarray
    route: np.ndarray
    route_valid: np.ndarray
    route_speed_limit: np.ndarray
    route_stop_s: np.ndarray
    route_stop_valid: np.ndarray
    goal: np.ndarray
    ego_status: np.ndarray
    ego_traffic_light: np.ndarray
    bev_raster: np.ndarray
    occ_agents: np.ndarray
    occ_observed: np.ndarray
    occ_occluded: np.ndarray
    flow: np.ndarray
    flow_origin_occupancy: np.ndarray
    ego_pose: np.ndarray
    current_index: np.ndarray
    scenario_id: str

    def array_fields(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "scenario_id"}


def collate(samples: Sequence[HPPSample]) -> HPPBatch:
    """Stack samples into a batch (use as ``DataLoader(collate_fn=collate)``)."""
    if not samples:
        raise ValueError("collate() needs at least one sample")
    stacked: dict[str, Any] = {}
    for name in samples[0].array_fields():
        stacked[name] = torch.from_numpy(np.stack([getattr(s, name) for s in samples]))
    stacked["scenario_id"] = [s.scenario_id for s in samples]
    return HPPBatch(**stacked)

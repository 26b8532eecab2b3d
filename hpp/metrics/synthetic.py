"""Hand-built :class:`~hpp.data.batch.HPPBatch` objects for unit tests of metrics and baselines
(zero-filled, shapes from a :class:`DataConfig`; tests fill in what they need)."""

from __future__ import annotations

import torch

from hpp.config import DataConfig
from hpp.data.batch import HPPBatch


def empty_batch(
    cfg: DataConfig, batch_size: int = 1, num_map_polylines: int = 1, points_per_polyline: int = 2
) -> HPPBatch:
    """All-padding batch with the preset's agent/time/grid sizes (map kept tiny)."""
    b, n, th, tf = batch_size, cfg.num_agents, cfg.history_steps, cfg.future_steps
    k, h, w = cfg.num_occupancy_frames, cfg.grid_height, cfg.grid_width
    f32, bl, i64 = torch.float32, torch.bool, torch.int64
    return HPPBatch(
        agent_history=torch.zeros(b, n, th, 13, dtype=f32),
        agent_history_valid=torch.zeros(b, n, th, dtype=bl),
        agent_valid=torch.zeros(b, n, dtype=bl),
        agent_type=torch.zeros(b, n, dtype=i64),
        agent_predict=torch.zeros(b, n, dtype=bl),
        agent_track_index=torch.full((b, n), -1, dtype=i64),
        agent_future=torch.zeros(b, n, tf, 5, dtype=f32),
        agent_future_valid=torch.zeros(b, n, tf, dtype=bl),
        map_points=torch.zeros(b, num_map_polylines, points_per_polyline, 4, dtype=f32),
        map_point_valid=torch.zeros(b, num_map_polylines, points_per_polyline, dtype=bl),
        map_valid=torch.zeros(b, num_map_polylines, dtype=bl),
        map_type=torch.zeros(b, num_map_polylines, dtype=i64),
        map_traffic_light=torch.zeros(b, num_map_polylines, dtype=i64),
        map_speed_limit=torch.zeros(b, num_map_polylines, dtype=f32),
        route=torch.zeros(b, cfg.route_points, 5, dtype=f32),
        route_valid=torch.zeros(b, cfg.route_points, dtype=bl),
        route_speed_limit=torch.zeros(b, cfg.route_points, dtype=f32),
        route_stop_s=torch.zeros(b, dtype=f32),
        route_stop_valid=torch.zeros(b, dtype=bl),
        goal=torch.zeros(b, 2, dtype=f32),
        ego_status=torch.zeros(b, 5, dtype=f32),
        ego_traffic_light=torch.zeros(b, dtype=i64),
        bev_raster=torch.zeros(b, 1, h, w, dtype=f32),
        occ_agents=torch.zeros(b, k, h, w, n, dtype=bl),
        occ_observed=torch.zeros(b, k, h, w, dtype=bl),
        occ_occluded=torch.zeros(b, k, h, w, dtype=bl),
        flow=torch.zeros(b, k, h, w, 2, dtype=f32),
        flow_origin_occupancy=torch.zeros(b, k, h, w, dtype=bl),
        ego_pose=torch.zeros(b, 3, dtype=torch.float64),
        current_index=torch.zeros(b, dtype=i64),
        scenario_id=[f"synthetic-{i}" for i in range(b)],
    ).validate()


def set_agent(
    batch: HPPBatch,
    b: int,
    slot: int,
    x: float,
    y: float,
    vx: float,
    vy: float,
    heading: float = 0.0,
    length: float = 4.5,
    width: float = 2.0,
    agent_type: int = 1,
    dt: float = 0.1,
    future: bool = True,
) -> None:
    """Put a valid agent moving at constant velocity in ``(b, slot)``: history ending at (x, y),
    and (if ``future``) a logged constant-velocity future with validity."""
    th = batch.agent_history.shape[2]
    tf = batch.agent_future.shape[2]
    t_h = dt * torch.arange(-(th - 1), 1, dtype=torch.float32)
    hist = batch.agent_history[b, slot]
    hist[:, 0], hist[:, 1] = x + vx * t_h, y + vy * t_h
    hist[:, 2], hist[:, 3] = torch.cos(torch.tensor(heading)), torch.sin(torch.tensor(heading))
    hist[:, 4], hist[:, 5], hist[:, 6], hist[:, 7], hist[:, 8] = vx, vy, length, width, 1.5
    hist[:, 8 + agent_type] = 1.0 if 1 <= agent_type <= 4 else 0.0
    batch.agent_history_valid[b, slot] = True
    batch.agent_valid[b, slot] = True
    batch.agent_type[b, slot] = agent_type
    batch.agent_track_index[b, slot] = slot
    if future:
        t_f = dt * torch.arange(1, tf + 1, dtype=torch.float32)
        fut = batch.agent_future[b, slot]
        fut[:, 0], fut[:, 1], fut[:, 2] = x + vx * t_f, y + vy * t_f, heading
        fut[:, 3], fut[:, 4] = vx, vy
        batch.agent_future_valid[b, slot] = True

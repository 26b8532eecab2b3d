"""Constant-velocity baselines on an :class:`~hpp.data.batch.HPPBatch` (the "CV" column of
``hpp eval``).

Every agent keeps its current state (last history step: x, y, vx, vy, heading from cos/sin,
length, width; ego frame) for the whole horizon. All functions are vectorised over samples,
agents, modes and frames.
"""

from __future__ import annotations

import torch

from hpp.config import DataConfig
from hpp.data.batch import HPPBatch

# agent_history columns (hpp.data.batch.AGENT_FEATURES)
_X, _Y, _COS, _SIN, _VX, _VY, _LEN, _WID = 0, 1, 2, 3, 4, 5, 6, 7


def _current(batch: HPPBatch):
    h = batch.agent_history[:, :, -1].to(torch.float32)
    return (
        h[..., _X : _Y + 1],
        h[..., _VX : _VY + 1],
        torch.atan2(h[..., _SIN], h[..., _COS]),
        h[..., _LEN],
        h[..., _WID],
    )


def mode_speed_factors(num_modes: int, spread: float = 0.2) -> torch.Tensor:
    """Speed multipliers of the CV modes: 1, 1-s, 1+s, 1-2s, 1+2s, ... (mode 0 = pure CV)."""
    k = torch.arange(num_modes, dtype=torch.float32)
    step = torch.ceil(k / 2)
    sign = torch.where(k % 2 == 1, -1.0, 1.0)
    return (1.0 + sign * step * spread).clamp_min(0.0)


def constant_velocity_predictions(
    batch: HPPBatch, num_steps: int, dt: float, num_modes: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant-velocity futures of every agent slot.

    Returns:
        trajectories ``(B, N_A, M, T, 2)``: ``xy + f_m * v * dt * (t + 1)`` with the mode speed
        factors :func:`mode_speed_factors` (mode 0 is plain CV); zeros for invalid slots.
        scores ``(B, N_A, M)``: ``exp(-m)`` normalised (mode 0 highest); zeros for invalid slots.
    """
    xy, v, _, _, _ = _current(batch)
    t = dt * torch.arange(1, num_steps + 1, dtype=torch.float32)
    f = mode_speed_factors(num_modes)
    traj = (
        xy[:, :, None, None, :] + f[None, None, :, None, None] * v[:, :, None, None, :] * t[None, None, None, :, None]
    )
    valid = batch.agent_valid.to(torch.bool)
    traj = traj * valid[:, :, None, None, None]
    w = torch.exp(-torch.arange(num_modes, dtype=torch.float32))
    scores = (w / w.sum()).expand(*valid.shape, num_modes) * valid[..., None]
    return traj, scores


def constant_velocity_plan(batch: HPPBatch, plan_steps: int, dt: float) -> torch.Tensor:
    """The ego (slot 0) moved at its current velocity: ``(B, T, 2)``."""
    traj, _ = constant_velocity_predictions(batch, plan_steps, dt, 1)
    return traj[:, 0, 0]


def _box_points(data_cfg: DataConfig, dtype=torch.float32) -> torch.Tensor:
    """Unit box sample points ``(P, 2)`` in [-0.5, 0.5]^2 (Waymo: 48 along the length, 16 along
    the width), to be scaled by (length, width)."""
    ul = torch.linspace(-0.5, 0.5, data_cfg.box_points_length, dtype=dtype)
    uw = torch.linspace(-0.5, 0.5, data_cfg.box_points_width, dtype=dtype)
    gl, gw = torch.meshgrid(ul, uw, indexing="ij")
    return torch.stack([gl.reshape(-1), gw.reshape(-1)], -1)


def _occupancy_agents(batch: HPPBatch, data_cfg: DataConfig) -> torch.Tensor:
    """``(B, N_A)`` slots rendered: valid now, of an occupancy type, ego only if configured."""
    types = torch.tensor(data_cfg.occupancy_types, dtype=batch.agent_type.dtype)
    keep = batch.agent_valid.to(torch.bool) & (batch.agent_type[..., None] == types).any(-1)
    if not data_cfg.occupancy_include_ego:
        keep = keep.clone()
        keep[:, 0] = False
    return keep


def _rasterise_points(batch: HPPBatch, data_cfg: DataConfig):
    """Grid cells of every box sample point at every occupancy frame.

    Returns (flat cell index ``(B, N_A, K, P)`` into ``B*K*H*W``, in-grid-and-rendered mask of
    the same shape)."""
    xy, v, heading, length, width = _current(batch)
    b, n = xy.shape[:2]
    frames = torch.tensor(data_cfg.occupancy_frames, dtype=torch.float32) * data_cfg.dt  # (K,)
    k = frames.numel()
    centre = xy[:, :, None, :] + v[:, :, None, :] * frames[None, None, :, None]  # (B,N,K,2)
    unit = _box_points(data_cfg)  # (P, 2)
    lon = unit[:, 0] * length[..., None]  # (B, N, P)
    lat = unit[:, 1] * width[..., None]
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    px = lon * c - lat * s
    py = lon * s + lat * c
    x = centre[..., 0:1] + px[:, :, None, :]  # (B, N, K, P)
    y = centre[..., 1:2] + py[:, :, None, :]
    ppm = data_cfg.pixels_per_meter
    h, w = data_cfg.grid_height, data_cfg.grid_width
    row = data_cfg.ego_row - torch.round(x * ppm).to(torch.int64)
    col = data_cfg.ego_col - torch.round(y * ppm).to(torch.int64)
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    keep = inside & _occupancy_agents(batch, data_cfg)[:, :, None, None]
    bi = torch.arange(b).view(b, 1, 1, 1)
    ki = torch.arange(k).view(1, 1, k, 1)
    flat = ((bi * k + ki) * h + row.clamp(0, h - 1)) * w + col.clamp(0, w - 1)
    return flat, keep


def constant_velocity_occupancy(batch: HPPBatch, data_cfg: DataConfig) -> torch.Tensor:
    """Observed occupancy ``(B, T_occ, H, W)`` float32 in {0, 1}: every valid agent slot of the
    occupancy types (the ego only if ``occupancy_include_ego``) has its box (length/width/heading
    of the current step, ``box_points_length x box_points_width`` interior points, Waymo-style)
    moved at constant velocity to each occupancy frame and rasterised with the
    :mod:`hpp.config` grid convention ``row = ego_row - round(x ppm)``,
    ``col = ego_col - round(y ppm)``."""
    flat, keep = _rasterise_points(batch, data_cfg)
    b, k = batch.batch_size, data_cfg.num_occupancy_frames
    out = torch.zeros(b * k * data_cfg.grid_height * data_cfg.grid_width, dtype=torch.float32)
    out[flat[keep]] = 1.0
    return out.view(b, k, data_cfg.grid_height, data_cfg.grid_width)


def constant_velocity_flow(batch: HPPBatch, data_cfg: DataConfig) -> torch.Tensor:
    """Backward flow ``(B, T_occ, H, W, 2)`` (d_col, d_row) in grid cells: at each cell a CV box
    covers at frame k, the displacement to where that point was ``flow_interval`` steps earlier
    (``d_col = vy * tau * ppm``, ``d_row = vx * tau * ppm``, tau = flow_interval * dt), averaged
    over the points falling in the cell (as Waymo's renderer does); zero elsewhere."""
    flat, keep = _rasterise_points(batch, data_cfg)
    _, v, _, _, _ = _current(batch)
    tau = data_cfg.flow_interval * data_cfg.dt * data_cfg.pixels_per_meter
    f = torch.stack([v[..., 1] * tau, v[..., 0] * tau], -1)  # (B, N, 2)
    f = f[:, :, None, None, :].expand(*flat.shape, 2)
    b, k = batch.batch_size, data_cfg.num_occupancy_frames
    size = b * k * data_cfg.grid_height * data_cfg.grid_width
    total = torch.zeros(size, 2, dtype=torch.float32).index_add_(0, flat[keep], f[keep])
    count = torch.zeros(size, dtype=torch.float32).index_add_(
        0, flat[keep], torch.ones_like(flat[keep], dtype=torch.float32)
    )
    flow = total / count.clamp_min(1.0)[:, None]
    return flow.view(b, k, data_cfg.grid_height, data_cfg.grid_width, 2)

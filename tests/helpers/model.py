"""Batches for the network tests and benchmarks: ``real_batch`` (REAL WOMD samples through
``build_sample`` + ``collate``, sample 0 from a scenario with fewer tracks than agent slots, so
padding is present) and ``random_batch`` (same contract, random values, for tests that vary sizes
freely); ``shared_state`` copies weights between two configs of one network."""

from __future__ import annotations

import math

import numpy as np
import torch

from hpp.config import DataConfig
from hpp.data.batch import MAP_TYPES, NUM_AGENT_TYPES, TRAFFIC_LIGHT_STATES, HPPBatch
from hpp.model.config import bev_in_channels


def random_batch(data_cfg: DataConfig, batch_size: int, seed: int) -> HPPBatch:
    g = np.random.default_rng(seed)
    B, N, Th, Tf = batch_size, data_cfg.num_agents, data_cfg.history_steps, data_cfg.future_steps
    NM, P, R = data_cfg.num_map_polylines, data_cfg.points_per_polyline, data_cfg.route_points
    T_occ, H, W = data_cfg.num_occupancy_frames, data_cfg.grid_height, data_cfg.grid_width
    dt = data_cfg.dt
    f32 = np.float32

    n_valid = g.integers(max(2, N // 2), N + 1, size=B)
    n_valid[0] = N - 1 if N > 2 else N  # sample 0: exactly one padded agent slot
    agent_valid = np.arange(N)[None] < n_valid[:, None]
    agent_type = np.where(agent_valid, g.integers(1, NUM_AGENT_TYPES - 1, size=(B, N)), 0)
    agent_type[:, 0] = 1
    pos = g.uniform(-25, 25, size=(B, N, 2))
    pos[:, 0] = 0.0
    heading = g.uniform(-math.pi, math.pi, size=(B, N))
    heading[:, 0] = 0.0
    speed = g.uniform(0, 12, size=(B, N))
    t_hist = (np.arange(Th) - (Th - 1)) * dt
    vel = np.stack((np.cos(heading), np.sin(heading)), -1) * speed[..., None]
    hist_xy = pos[:, :, None] + vel[:, :, None] * t_hist[None, None, :, None]
    start = g.integers(0, max(1, Th // 2), size=(B, N))
    start[:, 0] = 0
    hist_valid = (np.arange(Th)[None, None] >= start[..., None]) & agent_valid[..., None]
    hist = np.zeros((B, N, Th, 13), f32)
    hist[..., 0:2] = hist_xy
    hist[..., 2] = np.cos(heading)[..., None]
    hist[..., 3] = np.sin(heading)[..., None]
    hist[..., 4:6] = vel[:, :, None]
    hist[..., 6] = 4.5
    hist[..., 7] = 2.0
    hist[..., 8] = 1.6
    onehot = np.eye(4, dtype=f32)[np.clip(agent_type - 1, 0, 3)]
    hist[..., 9:13] = onehot[:, :, None]
    hist *= hist_valid[..., None]

    t_fut = np.arange(1, Tf + 1) * dt
    fut = np.zeros((B, N, Tf, 5), f32)
    fut[..., 0:2] = pos[:, :, None] + vel[:, :, None] * t_fut[None, None, :, None]
    fut[..., 2] = heading[..., None]
    fut[..., 3:5] = vel[:, :, None]
    fut_valid = agent_valid[..., None] & (g.uniform(size=(B, N, Tf)) > 0.05)
    fut_valid[:, 0] = True
    fut *= fut_valid[..., None]

    nm_valid = g.integers(max(1, NM // 2), NM + 1, size=B)
    map_valid = np.arange(NM)[None] < nm_valid[:, None]
    n_pts = g.integers(2, P + 1, size=(B, NM))
    pt_valid = (np.arange(P)[None, None] < n_pts[..., None]) & map_valid[..., None]
    m_start = g.uniform(-40, 40, size=(B, NM, 2))
    m_dir = g.uniform(-math.pi, math.pi, size=(B, NM))
    step = np.arange(P) * 1.5
    pts = np.zeros((B, NM, P, 4), f32)
    pts[..., 0] = m_start[..., 0:1] + np.cos(m_dir)[..., None] * step
    pts[..., 1] = m_start[..., 1:2] + np.sin(m_dir)[..., None] * step
    pts[..., 2] = np.cos(m_dir)[..., None]
    pts[..., 3] = np.sin(m_dir)[..., None]
    pts *= pt_valid[..., None]
    map_type = np.where(map_valid, g.integers(0, len(MAP_TYPES), size=(B, NM)), 0)
    map_tl = np.where(map_valid, g.integers(0, len(TRAFFIC_LIGHT_STATES), size=(B, NM)), 0)
    map_speed = np.where(map_valid, g.uniform(0, 20, size=(B, NM)), 0).astype(f32)

    r_valid = np.arange(R)[None] < g.integers(R // 2, R + 1, size=B)[:, None]
    route = np.zeros((B, R, 5), f32)
    s = np.arange(R) * data_cfg.route_spacing_m
    route[..., 0] = s
    route[..., 4] = s
    route *= r_valid[..., None]
    route_speed = (r_valid * 13.0).astype(f32)
    stop_valid = g.uniform(size=B) > 0.5
    stop_s = np.where(stop_valid, g.uniform(5, 40, size=B), 0).astype(f32)
    goal = fut[:, 0, data_cfg.plan_steps - 1, 0:2].copy()
    ego_status = np.zeros((B, 5), f32)
    ego_status[:, 0] = speed[:, 0]
    ego_status[:, 2] = speed[:, 0]

    C = bev_in_channels(data_cfg)
    bev = (g.uniform(size=(B, C, H, W)) > 0.97).astype(f32)
    occ_agents = (g.uniform(size=(B, T_occ, H, W, N)) > 0.995) & agent_valid[:, None, None, None]
    occ_observed = occ_agents.any(-1)
    occ_occluded = g.uniform(size=(B, T_occ, H, W)) > 0.999
    flow = (g.normal(size=(B, T_occ, H, W, 2)) * occ_observed[..., None]).astype(f32)

    t = torch.from_numpy
    return HPPBatch(
        agent_history=t(hist),
        agent_history_valid=t(hist_valid),
        agent_valid=t(agent_valid),
        agent_type=t(agent_type.astype(np.int64)),
        agent_predict=t(agent_valid.copy()),
        agent_track_index=t(np.where(agent_valid, np.arange(N)[None], -1).astype(np.int64)),
        agent_future=t(fut),
        agent_future_valid=t(fut_valid),
        map_points=t(pts),
        map_point_valid=t(pt_valid),
        map_valid=t(map_valid),
        map_type=t(map_type.astype(np.int64)),
        map_traffic_light=t(map_tl.astype(np.int64)),
        map_speed_limit=t(map_speed),
        route=t(route),
        route_valid=t(r_valid),
        route_speed_limit=t(route_speed),
        route_stop_s=t(stop_s),
        route_stop_valid=t(stop_valid),
        goal=t(goal),
        ego_status=t(ego_status),
        ego_traffic_light=t(g.integers(0, len(TRAFFIC_LIGHT_STATES), size=B).astype(np.int64)),
        bev_raster=t(bev),
        occ_agents=t(occ_agents),
        occ_observed=t(occ_observed),
        occ_occluded=t(occ_occluded),
        flow=t(flow),
        flow_origin_occupancy=t(occ_observed.copy()),
        ego_pose=t(np.zeros((B, 3))),
        current_index=t(np.full(B, 10, dtype=np.int64)),
        scenario_id=[f"random-{seed}-{i}" for i in range(B)],
    ).validate(data_cfg)


#: A 5-track scenario (padding for every preset) and varied real scenes for the other samples.
SMALL_SCENARIO = "sd_waymo_tfrecord-00001-of-01000_49.pkl"
REAL_SCENARIOS = (
    "sd_waymo_2a1e44d405a6833f.pkl",
    "sd_waymo_1d71990efc3c6c0e.pkl",
    "sd_waymo_a3bb37c25ce56418.pkl",
    "sd_waymo_8a346109094cd5aa.pkl",
    "sd_waymo_1b076986122dc653.pkl",
    "sd_waymo_c403d5992cab9e0.pkl",
    "sd_waymo_4b60f9400a30ceaf.pkl",
    "sd_waymo_84fbf34a8b342c84.pkl",
)


def real_batch(root, data_cfg: DataConfig, batch_size: int, seed: int) -> HPPBatch:
    from hpp.data.batch import collate
    from hpp.data.features import build_sample
    from hpp.data.readers import read_scenarionet
    from hpp.data.sampling import sample_indices

    names = [SMALL_SCENARIO] + [REAL_SCENARIOS[(seed + i) % len(REAL_SCENARIOS)] for i in range(batch_size - 1)]
    samples = []
    for name in names:
        scenario = read_scenarionet(root / "womd" / "scenarionet" / name)
        pairs = sample_indices(scenario, data_cfg)
        current, ego = pairs[seed % len(pairs)]
        samples.append(build_sample(scenario, current, ego, data_cfg))
    return collate(samples)


def shared_state(src: torch.nn.Module, dst: torch.nn.Module) -> None:
    """Copy into ``dst`` every parameter/buffer of ``src`` with the same name and shape (the
    rest of ``dst`` keeps its init): two configs of one network compared with equal weights."""
    own = dst.state_dict()
    dst.load_state_dict(
        {k: v for k, v in src.state_dict().items() if k in own and own[k].shape == v.shape}, strict=False
    )

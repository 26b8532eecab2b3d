"""Scenarios MetaDrive cannot read as they are: our :class:`~hpp.data.scenario.Scenario` ->
a ScenarioNet pickle in the cache.

MetaDrive's ScenarioEnv reads ScenarioNet ``.pkl`` files and steps them at 0.1 s per log step.
Two kinds of inputs need a conversion, written to ``<cache>/converted/`` (never next to the data):

* native WOMD TFRecords (read by :mod:`hpp.data.readers.womd`);
* logs at another rate (nuScenes trainval keyframes, 2 Hz): :func:`resample_scenario`
  interpolates them to 10 Hz first (positions, velocities, sizes linearly; headings along the
  shorter arc; a step is valid only between two valid recorded steps; traffic-light states hold
  the last recorded state).

The planner then drives the converted (10 Hz) scenario too, so planner and simulator see the
same log.
"""

from __future__ import annotations

import dataclasses
import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np

from hpp.data.scenario import HEADING, LaneState, MapKind, ObjectType, Scenario, TrafficLights

TARGET_DT = 0.1


def resample_scenario(scenario: Scenario, dt: float = TARGET_DT) -> Scenario:
    """``scenario`` re-timed to steps of ``dt`` (see the module docstring); unchanged when it
    already has that step. Shapes: ``states (N, T', 9)``, ``valid (N, T')`` with
    ``T' = floor((T - 1) * dt_old / dt) + 1``; ``current_index`` is scaled to the nearest step."""
    old = float(scenario.dt)
    if abs(old - dt) < 1e-3:
        return scenario
    T = scenario.num_steps
    t_new = np.arange(int(np.floor((T - 1) * old / dt + 1e-6)) + 1) * dt
    pos = t_new / old
    i0 = np.minimum(np.floor(pos + 1e-9).astype(int), T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = np.clip(pos - i0, 0.0, 1.0)
    exact = w < 1e-6
    s0, s1 = scenario.states[:, i0], scenario.states[:, i1]  # (N, T', 9)
    states = s0 + (s1 - s0) * w[None, :, None]
    dh = np.arctan2(np.sin(s1[..., HEADING] - s0[..., HEADING]), np.cos(s1[..., HEADING] - s0[..., HEADING]))
    h = s0[..., HEADING] + dh * w[None]
    states[..., HEADING] = np.arctan2(np.sin(h), np.cos(h))
    valid = scenario.valid[:, i0] & (scenario.valid[:, i1] | exact[None])
    states[~valid] = 0.0
    tl = scenario.traffic_lights
    lights = TrafficLights(tl.lane_ids, tl.states[i0], tl.observed[i0], tl.stop_points)
    meta = dict(scenario.metadata)
    meta["resampled_from_dt"] = old
    return dataclasses.replace(
        scenario,
        timestamps=float(scenario.timestamps[0]) + t_new,
        dt=dt,
        current_index=int(round(scenario.current_index * old / dt)),
        states=states,
        valid=valid,
        traffic_lights=lights,
        metadata=meta,
    )


_TYPE_NAMES = {
    int(ObjectType.VEHICLE): "VEHICLE",
    int(ObjectType.PEDESTRIAN): "PEDESTRIAN",
    int(ObjectType.CYCLIST): "CYCLIST",
}


def to_scenarionet(scenario: Scenario) -> dict[str, Any]:
    """The ScenarioNet dict (``../shared/specs/scenarionet-format.md``) of ``scenario``, with the
    metadata keys MetaDrive checks (``metadrive_processed``, ``coordinate``, ``timestep``)."""
    T = scenario.num_steps
    f32 = np.float32
    tracks = {}
    for row, tid in enumerate(scenario.track_ids):
        s = scenario.states[row]
        kind = _TYPE_NAMES.get(int(scenario.object_types[row]), "OTHER")
        tracks[str(tid)] = {
            "type": kind,
            "state": {
                "position": s[:, 0:3].astype(f32),
                "length": s[:, 3].astype(f32),
                "width": s[:, 4].astype(f32),
                "height": s[:, 5].astype(f32),
                "heading": s[:, HEADING].astype(f32),
                "velocity": s[:, 7:9].astype(f32),
                "valid": scenario.valid[row].copy(),
            },
            "metadata": {"object_id": str(tid), "type": kind, "track_length": T, "dataset": scenario.dataset},
        }
    features: dict[str, Any] = {}
    for f in scenario.map_features:
        pts = np.asarray(f.points, np.float64)
        if f.kind == MapKind.LANE:
            entry = {
                "type": f.type,
                "polyline": pts,
                "interpolating": False,
                "entry_lanes": list(f.entry_lanes),
                "exit_lanes": list(f.exit_lanes),
                "left_neighbor": [{"feature_id": n} for n in f.left_neighbors],
                "right_neighbor": [{"feature_id": n} for n in f.right_neighbors],
                "left_boundaries": [],
                "right_boundaries": [],
            }
            if np.isfinite(f.speed_limit_mph):
                entry["speed_limit_mph"] = float(f.speed_limit_mph)
        elif f.kind == MapKind.STOP_SIGN:
            entry = {"type": f.type, "lane": list(f.controlled_lanes), "position": pts[0]}
        elif f.is_polygon:
            entry = {"type": f.type, "polygon": pts}
        else:
            entry = {"type": f.type, "polyline": pts}
        features[str(f.id)] = entry
    tl = scenario.traffic_lights
    lights = {}
    for j, lane in enumerate(tl.lane_ids):
        states = [
            None if not tl.observed[t, j] else f"LANE_STATE_{LaneState(int(tl.states[t, j])).name}" for t in range(T)
        ]
        lights[str(lane)] = {
            "type": "TRAFFIC_LIGHT",
            "lane": str(lane),
            "stop_point": tl.stop_points[j].astype(f32),
            "state": {"object_state": states},
            "metadata": {"dataset": scenario.dataset},
        }
    sdc = str(scenario.track_ids[scenario.sdc_index])
    metadata = {
        "scenario_id": str(scenario.scenario_id),
        "id": str(scenario.scenario_id),
        "dataset": scenario.dataset,
        "ts": np.asarray(scenario.timestamps, np.float64),
        "timestep": float(scenario.dt),
        "sdc_id": sdc,
        "sdc_track_index": int(scenario.sdc_index),
        "current_time_index": int(scenario.current_index),
        "metadrive_processed": False,
        "coordinate": "waymo",
        "track_length": T,
        "converted_by": "hpp.sim.metadrive_convert",
        "converted_from": str(scenario.source),
    }
    return {
        "id": str(scenario.scenario_id),
        "version": "hpp-converted",
        "length": T,
        "tracks": tracks,
        "dynamic_map_states": lights,
        "map_features": features,
        "metadata": metadata,
    }


def write_converted(scenario: Scenario, cache_dir: str | Path) -> Path:
    """Write :func:`to_scenarionet` of ``scenario`` to ``<cache_dir>/converted/sd_<dataset>_<id>.pkl``."""
    out = Path(cache_dir) / "converted"
    out.mkdir(parents=True, exist_ok=True)
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", f"sd_{scenario.dataset}_{scenario.scenario_id}")
    path = out / f"{safe}.pkl"
    with open(path, "wb") as handle:
        pickle.dump(to_scenarionet(scenario), handle, protocol=4)
    return path

"""Synthetic scenarios for the simulator tests (a straight two-lane road, constant-speed and
braking tracks)."""

from __future__ import annotations

import numpy as np

from hpp.data.scenario import MapFeature, MapKind, ObjectType, Scenario, TrafficLights


def straight_road() -> tuple[MapFeature, ...]:
    xs = np.linspace(-50.0, 250.0, 151)

    def line(y):
        return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], -1)

    return (
        MapFeature("lane0", MapKind.LANE, "LANE_SURFACE_STREET", line(0.0), speed_limit_mph=30.0),
        MapFeature("lane1", MapKind.LANE, "LANE_SURFACE_STREET", line(3.7), speed_limit_mph=30.0),
        MapFeature("edge_r", MapKind.ROAD_EDGE, "ROAD_EDGE_BOUNDARY", line(-1.85)),
        MapFeature("edge_l", MapKind.ROAD_EDGE, "ROAD_EDGE_BOUNDARY", line(5.55)),
    )


def track(x: np.ndarray, y: float | np.ndarray, length: float = 4.8, width: float = 2.0, dt: float = 0.1) -> np.ndarray:
    """(T, 9) states of a vehicle driving along +x."""
    x = np.asarray(x, np.float64)
    y = np.broadcast_to(np.asarray(y, np.float64), x.shape)
    vx = np.gradient(x, dt)
    out = np.zeros((len(x), 9))
    out[:, 0], out[:, 1], out[:, 3], out[:, 4], out[:, 5] = x, y, length, width, 1.6
    out[:, 7] = vx
    return out


def braking_profile(t: np.ndarray, x0: float, v0: float, t_brake: float, decel: float) -> np.ndarray:
    """Positions of constant speed ``v0`` until ``t_brake``, then ``-decel`` to a stop."""
    tb = np.clip(t - t_brake, 0.0, v0 / decel)
    return x0 + v0 * np.minimum(t, t_brake) + v0 * tb - 0.5 * decel * tb**2


def make_scenario(
    tracks: list[np.ndarray],
    sdc_index: int = 0,
    num_steps: int = 91,
    dt: float = 0.1,
    current_index: int = 10,
    scenario_id: str = "synthetic",
) -> Scenario:
    states = np.stack(tracks)
    n = len(tracks)
    return Scenario(
        scenario_id=scenario_id,
        dataset="synthetic",
        source="synthetic",
        timestamps=dt * np.arange(num_steps),
        dt=dt,
        current_index=current_index,
        sdc_index=sdc_index,
        track_ids=tuple(f"t{i}" for i in range(n)),
        object_types=np.full(n, int(ObjectType.VEHICLE), np.int8),
        states=states,
        valid=np.ones((n, num_steps), bool),
        tracks_to_predict=np.zeros(0, np.int64),
        objects_of_interest=np.zeros(0, np.int64),
        map_features=straight_road(),
        traffic_lights=TrafficLights.empty(num_steps),
    )

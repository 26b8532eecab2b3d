"""Training augmentation that keeps a scenario physically and legally valid.

:func:`mirror_scenario` reflects a scenario across its world x axis (y -> -y). Every track, map
element and stop line is reflected together, so the mirrored log is a consistent recording of
the same traffic in a left-hand-traffic country: vehicles keep to the left, lanes keep their
successors and lights, lane-change neighbours swap sides, and every trajectory keeps its speed,
curvature magnitude and timing. The result is applied *before* the features are built, so
rasters, routes, goals and occupancy targets are all computed from the mirrored world with no
pixel-rounding shift (flipping the BEV tensor itself would move the ego by one cell on an
even-sized grid).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from hpp.data.scenario import HEADING, VY, MapFeature, Scenario, TrafficLights, Y


def _mirror_points(points: np.ndarray) -> np.ndarray:
    out = np.array(points, dtype=np.float64, copy=True)
    if out.size:
        out[..., 1] = -out[..., 1]
    return out


def _mirror_feature(feature: MapFeature) -> MapFeature:
    return dataclasses.replace(
        feature,
        points=_mirror_points(feature.points),
        left_neighbors=feature.right_neighbors,
        right_neighbors=feature.left_neighbors,
    )


def mirror_scenario(scenario: Scenario) -> Scenario:
    """The scenario reflected across the world x axis (module docstring).

    Tracks: ``y``, ``heading`` and ``vy`` change sign (lengths, widths, heights, ``x``, ``z``,
    ``vx`` and validity are unchanged). Map: every polyline / polygon point's ``y`` changes sign
    and left / right lane neighbours swap. Traffic lights: stop points are reflected, states are
    unchanged. ``scenario_id`` is kept (so the split of the scenario is unchanged) and
    ``metadata["mirrored"]`` is set.
    """
    states = np.array(scenario.states, copy=True)
    states[..., Y] = -states[..., Y]
    states[..., VY] = -states[..., VY]
    heading = -states[..., HEADING]
    # Keep headings in (-pi, pi] as the readers write them.
    states[..., HEADING] = np.where(heading <= -np.pi, heading + 2 * np.pi, heading)
    lights = scenario.traffic_lights
    mirrored_lights = TrafficLights(lights.lane_ids, lights.states, lights.observed, _mirror_points(lights.stop_points))
    return dataclasses.replace(
        scenario,
        states=states,
        map_features=tuple(_mirror_feature(f) for f in scenario.map_features),
        traffic_lights=mirrored_lights,
        metadata={**scenario.metadata, "mirrored": True},
    )

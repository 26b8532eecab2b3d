"""The dataset-independent scenario model that every reader produces.

Conventions: metres, seconds, radians; positions in the scenario's world frame. Enumerations
follow WOMD's protos (``ObjectType``, ``LaneState``) so that WOMD and ScenarioNet files give
identical values.
"""

from __future__ import annotations

import enum
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class ObjectType(enum.IntEnum):
    """WOMD ``Track.ObjectType``."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class LaneState(enum.IntEnum):
    """WOMD ``TrafficSignalLaneState.State`` (without the ``LANE_STATE_`` prefix)."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


class MapKind(str, enum.Enum):
    """Coarse kind of a map feature; the fine type (e.g. ``LANE_SURFACE_STREET``) is in ``MapFeature.type``."""

    LANE = "lane"
    ROAD_LINE = "road_line"
    ROAD_EDGE = "road_edge"
    CROSSWALK = "crosswalk"
    STOP_SIGN = "stop_sign"
    SPEED_BUMP = "speed_bump"
    DRIVEWAY = "driveway"
    UNKNOWN = "unknown"


#: Column order of :attr:`Scenario.states`.
STATE_FIELDS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy")
X, Y, Z, LENGTH, WIDTH, HEIGHT, HEADING, VX, VY = range(9)
#: Named column groups of ``Scenario.states``.
POSITION_XY = slice(X, Y + 1)
BOX_SIZE = slice(LENGTH, HEIGHT + 1)


@dataclass(frozen=True, eq=False)
class MapFeature:
    """One map element.

    Attributes:
        id: feature id as a string (lane links and traffic lights refer to it).
        kind: coarse kind.
        type: fine type name in WOMD/ScenarioNet spelling, e.g. ``LANE_SURFACE_STREET``,
            ``ROAD_LINE_SOLID_SINGLE_WHITE``, ``ROAD_EDGE_BOUNDARY``, ``CROSSWALK``.
        points: ``(P, 3)`` float64 polyline (lanes, lines, edges) or polygon (crosswalks, speed
            bumps, driveways), or the single position of a stop sign ``(1, 3)``.
        is_polygon: whether ``points`` is a closed polygon.
        speed_limit_mph: lanes only; NaN where unknown.
        entry_lanes, exit_lanes, left_neighbors, right_neighbors: lane ids (lanes only).
        controlled_lanes: lanes a stop sign controls (stop signs only).
    """

    id: str
    kind: MapKind
    type: str
    points: np.ndarray
    is_polygon: bool = False
    speed_limit_mph: float = float("nan")
    entry_lanes: tuple[str, ...] = ()
    exit_lanes: tuple[str, ...] = ()
    left_neighbors: tuple[str, ...] = ()
    right_neighbors: tuple[str, ...] = ()
    controlled_lanes: tuple[str, ...] = ()


@dataclass(frozen=True, eq=False)
class TrafficLights:
    """Per-step traffic-signal states of the controlled lanes.

    Attributes:
        lane_ids: ``(L,)`` ids of the controlled lanes (map feature ids).
        states: ``(T, L)`` int8 :class:`LaneState` values; 0 where unobserved or unknown.
        observed: ``(T, L)`` bool, whether the signal was observed at that step.
        stop_points: ``(L, 3)`` float64 stop-line point of each lane's signal.
    """

    lane_ids: tuple[str, ...]
    states: np.ndarray
    observed: np.ndarray
    stop_points: np.ndarray

    @staticmethod
    def empty(num_steps: int) -> "TrafficLights":
        return TrafficLights((), np.zeros((num_steps, 0), np.int8), np.zeros((num_steps, 0), bool), np.zeros((0, 3)))

    @property
    def num_observed_steps(self) -> int:
        """Number of steps at which at least one signal state was observed."""
        return int(self.observed.any(axis=1).sum()) if self.observed.size else 0


@dataclass(frozen=True, eq=False)
class Scenario:
    """A recorded driving scenario.

    Attributes:
        scenario_id: dataset scenario id.
        dataset: ``waymo``, ``nuscenes``, ``av2``, ``av2_sensor``, ...
        source: the file it was read from, plus ``#record`` for multi-record files.
        timestamps: ``(T,)`` float64 seconds.
        dt: step length in seconds.
        current_index: index of the "current" step (last history step).
        sdc_index: row of the self-driving car (ego) in the track arrays.
        track_ids: ``(N,)`` track ids as strings.
        object_types: ``(N,)`` int8 :class:`ObjectType`.
        states: ``(N, T, 9)`` float64 ``[x, y, z, length, width, height, heading, vx, vy]``
            (see :data:`STATE_FIELDS`); values at invalid steps are meaningless (zeros).
        valid: ``(N, T)`` bool.
        tracks_to_predict: ``(K,)`` int64 track rows the benchmark asks to predict.
        objects_of_interest: ``(J,)`` int64 track rows flagged as interacting.
        map_features: all map elements.
        traffic_lights: per-step signal states.
        metadata: dataset-specific extras (e.g. ``sdc_is_proxy``, ``split``).
    """

    scenario_id: str
    dataset: str
    source: str
    timestamps: np.ndarray
    dt: float
    current_index: int
    sdc_index: int
    track_ids: tuple[str, ...]
    object_types: np.ndarray
    states: np.ndarray
    valid: np.ndarray
    tracks_to_predict: np.ndarray
    objects_of_interest: np.ndarray
    map_features: tuple[MapFeature, ...]
    traffic_lights: TrafficLights
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def num_tracks(self) -> int:
        return int(self.states.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.states.shape[1])

    def map_feature_counts(self) -> dict[str, int]:
        """Number of map features per coarse kind (only kinds that occur)."""
        counts: dict[str, int] = {}
        for feature in self.map_features:
            counts[feature.kind.value] = counts.get(feature.kind.value, 0) + 1
        return dict(sorted(counts.items()))

    def features_of_kind(self, *kinds: MapKind) -> list[MapFeature]:
        return [f for f in self.map_features if f.kind in kinds]

    def summary(self) -> dict[str, Any]:
        """The `hpp inspect --json` record of this scenario."""
        return {
            "scenario_id": self.scenario_id,
            "dataset": self.dataset,
            "num_tracks": self.num_tracks,
            "num_steps": self.num_steps,
            "dt": round(float(self.dt), 6),
            "current_index": int(self.current_index),
            "sdc_index": int(self.sdc_index),
            "map_feature_counts": self.map_feature_counts(),
            "num_traffic_light_steps": self.traffic_lights.num_observed_steps,
        }


#: Lane speed limits of WOMD / ScenarioNet maps are in miles per hour.
MPH_TO_MPS = 0.44704

_MAP_CACHE: "weakref.WeakKeyDictionary[Scenario, dict[Any, Any]]" = weakref.WeakKeyDictionary()


def scenario_cache(scenario: Scenario) -> dict[Any, Any]:
    """A per-scenario-object cache dict (dropped with the scenario)."""
    cache = _MAP_CACHE.get(scenario)
    if cache is None:
        cache = {}
        _MAP_CACHE[scenario] = cache
    return cache

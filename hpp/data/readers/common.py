"""Shared conversion and validation for every reader."""

from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from hpp.data.scenario import LaneState, MapFeature, MapKind, Scenario, TrafficLights
from hpp.errors import ScenarioContentError


def map_kind_of(type_name: str) -> MapKind:
    """Coarse kind of a WOMD/ScenarioNet map type name."""
    if type_name.startswith("LANE"):
        return MapKind.LANE
    if type_name.startswith("ROAD_LINE") or type_name == "UNKNOWN_LINE":
        return MapKind.ROAD_LINE
    if type_name.startswith("ROAD_EDGE"):
        return MapKind.ROAD_EDGE
    return {
        "CROSSWALK": MapKind.CROSSWALK,
        "STOP_SIGN": MapKind.STOP_SIGN,
        "SPEED_BUMP": MapKind.SPEED_BUMP,
        "DRIVEWAY": MapKind.DRIVEWAY,
    }.get(type_name, MapKind.UNKNOWN)


def _ids(values: Iterable[Any] | None) -> tuple[str, ...]:
    return tuple(str(v) for v in (values or ()))


def map_feature_from_type(
    feature_id: str,
    type_name: str,
    points: Any,
    *,
    is_polygon: bool = False,
    position: Any = None,
    speed_limit_mph: Any = None,
    entry_lanes: Iterable[Any] | None = None,
    exit_lanes: Iterable[Any] | None = None,
    left_neighbors: Iterable[Any] | None = None,
    right_neighbors: Iterable[Any] | None = None,
    controlled_lanes: Iterable[Any] | None = None,
) -> MapFeature:
    """Build a :class:`MapFeature`; ``points`` may be ``None`` for stop signs (``position`` used)."""
    kind = map_kind_of(type_name)
    if points is None and position is not None:
        points = np.asarray(position, np.float64).reshape(1, -1)
    array = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64)
    if array.ndim == 1:
        array = array.reshape(1, -1)
    if array.shape[-1] == 2:
        array = np.concatenate([array, np.zeros((len(array), 1))], axis=1)
    speed = float(speed_limit_mph) if speed_limit_mph is not None else float("nan")
    return MapFeature(
        id=feature_id,
        kind=kind,
        type=type_name,
        points=array[:, :3],
        is_polygon=is_polygon or kind in (MapKind.CROSSWALK, MapKind.SPEED_BUMP, MapKind.DRIVEWAY),
        speed_limit_mph=speed,
        entry_lanes=_ids(entry_lanes),
        exit_lanes=_ids(exit_lanes),
        left_neighbors=_ids(left_neighbors),
        right_neighbors=_ids(right_neighbors),
        controlled_lanes=_ids(controlled_lanes),
    )


def parse_lane_state(value: Any) -> int:
    """A WOMD lane state given as an int or a (``LANE_STATE_``-prefixed) name → :class:`LaneState`."""
    if isinstance(value, (int, np.integer)):
        return int(value) if 0 <= int(value) <= 8 else 0
    name = str(value).removeprefix("LANE_STATE_")
    return int(LaneState[name]) if name in LaneState.__members__ else 0


def finalize_scenario(*, record: int | None, **fields: Any) -> Scenario:
    """Validate reader output and build the :class:`Scenario`.

    Raises :class:`ScenarioContentError` (naming the file and record) for: no tracks, an sdc
    index that is missing or out of range, non-finite states at valid steps, an empty map, and a
    current index outside the timeline. Non-finite values at *invalid* steps are zeroed, since
    readers promise zeros there.
    """
    path = fields["source"]
    states: np.ndarray = fields["states"]
    valid: np.ndarray = fields["valid"]
    num_tracks, num_steps = valid.shape
    if num_tracks == 0 or num_steps == 0:
        raise ScenarioContentError("scenario has no tracks or no steps", path=path, record=record)
    sdc = int(fields["sdc_index"])
    if not 0 <= sdc < num_tracks:
        raise ScenarioContentError(
            f"missing sdc: sdc index {sdc} is not one of the {num_tracks} tracks", path=path, record=record
        )
    bad = ~np.isfinite(states).all(axis=-1) & valid
    if bad.any():
        track, step = map(int, np.argwhere(bad)[0])
        raise ScenarioContentError(
            f"non-finite (NaN/inf) state at {int(bad.sum())} valid track steps, first: track "
            f"{fields['track_ids'][track]} step {step}",
            path=path,
            record=record,
        )
    states = np.where(valid[..., None], states, 0.0)
    if not fields["map_features"]:
        raise ScenarioContentError("scenario has an empty map (no map features)", path=path, record=record)
    if not 0 <= int(fields["current_index"]) < num_steps:
        raise ScenarioContentError(
            f"current index {fields['current_index']} outside 0..{num_steps - 1}", path=path, record=record
        )
    lights: TrafficLights = fields["traffic_lights"]
    if lights.states.shape[0] != num_steps:
        raise ScenarioContentError(
            f"traffic lights have {lights.states.shape[0]} steps, tracks {num_steps}", path=path, record=record
        )
    fields["states"] = states
    return Scenario(**fields)

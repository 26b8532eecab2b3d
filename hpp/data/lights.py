"""Traffic-light states in the coarse groups of :data:`hpp.data.batch.TRAFFIC_LIGHT_STATES`, per
controlled lane (shared by :mod:`hpp.data.features` and :mod:`hpp.data.route`)."""

from __future__ import annotations

import numpy as np

from hpp.data.batch import TRAFFIC_LIGHT_STATES
from hpp.data.scenario import LaneState, Scenario

#: :class:`LaneState` → index into :data:`TRAFFIC_LIGHT_STATES`.
LIGHT_GROUP = np.zeros(len(LaneState), np.int64)
for _state, _group in (
    (LaneState.ARROW_STOP, "STOP"),
    (LaneState.STOP, "STOP"),
    (LaneState.FLASHING_STOP, "STOP"),
    (LaneState.ARROW_CAUTION, "CAUTION"),
    (LaneState.CAUTION, "CAUTION"),
    (LaneState.FLASHING_CAUTION, "CAUTION"),
    (LaneState.ARROW_GO, "GO"),
    (LaneState.GO, "GO"),
):
    LIGHT_GROUP[_state] = TRAFFIC_LIGHT_STATES.index(_group)
LIGHT_STOP = TRAFFIC_LIGHT_STATES.index("STOP")


def light_groups_at(scenario: Scenario, step: int) -> np.ndarray:
    """``(L,)`` coarse signal state (index into TRAFFIC_LIGHT_STATES) of each controlled lane."""
    lights = scenario.traffic_lights
    if not len(lights.lane_ids):
        return np.zeros(0, np.int64)
    states = np.clip(lights.states[step].astype(np.int64), 0, len(LaneState) - 1)
    return np.where(lights.observed[step], LIGHT_GROUP[states], 0)


def light_columns(scenario: Scenario) -> dict[str, int]:
    """Lane id → column of :attr:`TrafficLights.states` (first signal of a lane)."""
    columns: dict[str, int] = {}
    for column, lane_id in enumerate(scenario.traffic_lights.lane_ids):
        columns.setdefault(lane_id, column)
    return columns

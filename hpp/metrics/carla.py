"""CARLA leaderboard driving score (spec §4; ``carla-simulator/leaderboard``
``leaderboard/utils/statistics_manager.py``).

Per route ``DS_i = RC_i * IS_i`` (RC in percent, 0-100; IS in [0, 1]); global scores are the mean
over routes: ``DS = mean_i(RC_i * IS_i)``, **not** ``mean(RC) * mean(IS)``.

Infraction models (they differ by version; pick the one the benchmark used):

* ``"1.0"`` (branch leaderboard-1.0): multiplicative ``IS = prod_j p_j^{n_j}`` with pedestrian
  0.50, vehicle 0.60, static/layout 0.65, red light 0.70, stop sign 0.80, and ``(1 - pct/100)``
  for outside-route-lanes. Route deviation, blocked agent and timeouts only cap RC.
* ``"2.0"``: as 1.0 plus scenario timeout 0.7, yield-to-emergency 0.7, each min-speed infraction
  ``1 - 0.3 (1 - pct/100)`` and outside lanes ``1 - pct/100``.
* ``"2.1"`` (additive, 2025): ``IS = (1 - pct_outside/100) / (1 + sum v)`` with pedestrian 1.0,
  vehicle 0.7, static 0.6, red light 0.4, stop 0.25, scenario timeout 0.4, yield 0.4, min speed
  ``0.4 (1 - pct/100)`` each.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import torch
from torchmetrics import Metric

from hpp.metrics._common import safe_div

INFRACTIONS = (
    "collision_pedestrian",
    "collision_vehicle",
    "collision_static",
    "red_light",
    "stop_sign",
    "scenario_timeout",
    "yield_emergency",
)

MULTIPLICATIVE = {
    "1.0": {
        "collision_pedestrian": 0.50,
        "collision_vehicle": 0.60,
        "collision_static": 0.65,
        "red_light": 0.70,
        "stop_sign": 0.80,
    },
    "2.0": {
        "collision_pedestrian": 0.50,
        "collision_vehicle": 0.60,
        "collision_static": 0.65,
        "red_light": 0.70,
        "stop_sign": 0.80,
        "scenario_timeout": 0.70,
        "yield_emergency": 0.70,
    },
}
ADDITIVE_21 = {
    "collision_pedestrian": 1.0,
    "collision_vehicle": 0.7,
    "collision_static": 0.6,
    "red_light": 0.4,
    "stop_sign": 0.25,
    "scenario_timeout": 0.4,
    "yield_emergency": 0.4,
}


@dataclass
class RouteRecord:
    """One route's outcome.

    Attributes:
        route_completion: RC in percent (0-100).
        infractions: counts per :data:`INFRACTIONS` name (missing = 0).
        outside_lanes_pct: percent of the route driven outside the route lanes.
        min_speed_pcts: for each min-speed infraction, the percent of the required speed reached
            (leaderboard 2.x only).
    """

    route_completion: float
    infractions: Mapping[str, int] = field(default_factory=dict)
    outside_lanes_pct: float = 0.0
    min_speed_pcts: Sequence[float] = ()


def infraction_score(route: RouteRecord, version: str = "1.0") -> float:
    """IS of one route under leaderboard ``version`` ("1.0", "2.0" or "2.1")."""
    unknown = set(route.infractions) - set(INFRACTIONS)
    if unknown:
        raise ValueError(f"unknown infraction names {sorted(unknown)}")
    if version in MULTIPLICATIVE:
        score = 1.0
        for name, coef in MULTIPLICATIVE[version].items():
            score *= coef ** int(route.infractions.get(name, 0))
        if version == "1.0" and route.infractions.get("scenario_timeout", 0) + route.infractions.get(
            "yield_emergency", 0
        ):
            raise ValueError("scenario_timeout / yield_emergency do not exist in leaderboard 1.0")
        if version == "2.0":
            for pct in route.min_speed_pcts:
                score *= 1.0 - 0.3 * (1.0 - pct / 100.0)
        return score * (1.0 - route.outside_lanes_pct / 100.0)
    if version == "2.1":
        penalty = sum(v * int(route.infractions.get(n, 0)) for n, v in ADDITIVE_21.items())
        penalty += sum(0.4 * (1.0 - pct / 100.0) for pct in route.min_speed_pcts)
        return (1.0 - route.outside_lanes_pct / 100.0) / (1.0 + penalty)
    raise ValueError(f"unknown leaderboard version {version!r}")


def route_driving_score(route: RouteRecord, version: str = "1.0") -> float:
    """``RC * IS`` (0-100)."""
    return route.route_completion * infraction_score(route, version)


def driving_score(routes: Sequence[RouteRecord], version: str = "1.0") -> dict[str, float]:
    """Mean over routes of DS, RC and IS (``nan`` for no route)."""
    m = DrivingScore(version)
    m.update(routes)
    return {k: float(v) for k, v in m.compute().items()}


class DrivingScore(Metric):
    """Mean per-route DS / RC / IS over all updated routes (sums, DDP-reducible)."""

    full_state_update = False
    higher_is_better = True

    def __init__(self, version: str = "1.0", **kwargs):
        super().__init__(**kwargs)
        self.version = version
        for n in ("ds", "rc", "is_", "count"):
            self.add_state(n, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, routes: Sequence[RouteRecord]) -> None:
        for r in routes:  # route records are Python objects; a handful per evaluation
            s = infraction_score(r, self.version)
            self.ds += r.route_completion * s
            self.rc += r.route_completion
            self.is_ += s
            self.count += 1

    def compute(self) -> dict[str, torch.Tensor]:
        return {
            "driving_score": safe_div(self.ds, self.count),
            "route_completion": safe_div(self.rc, self.count),
            "infraction_score": safe_div(self.is_, self.count),
        }

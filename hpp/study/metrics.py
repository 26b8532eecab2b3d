"""The study's metrics: names, display scales and which direction is better.

Metric keys (what tables, claims and :meth:`hpp.study.tables.StudyResults.values` take):
``raw.<m>`` / ``refined.<m>`` for a plan metric (:data:`PLAN_METRICS`; the network plan or the
row's refined plan), a bare prediction metric (:data:`PREDICTION_METRICS`), ``cl.<m>`` /
``cl_raw.<m>`` for a closed-loop metric (:data:`CLOSED_LOOP_METRICS`; the refined or the raw
plan driving).
"""

from __future__ import annotations

from dataclasses import dataclass

from hpp.errors import StudyError


@dataclass(frozen=True)
class MetricSpec:
    """How a metric is labelled, scaled for display and compared (``lower_is_better``)."""

    label: str
    scale: float
    digits: int
    lower_is_better: bool


#: Per-plan metrics (prefixed ``raw.`` / ``refined.``), from :func:`planning_outcomes`.
PLAN_METRICS = {
    "collision": MetricSpec("Collision (%)", 100.0, 2, True),
    "collision_1s": MetricSpec("Col. @1 s (%)", 100.0, 2, True),
    "collision_2s": MetricSpec("Col. @2 s (%)", 100.0, 2, True),
    "collision_3s": MetricSpec("Col. @3 s (%)", 100.0, 2, True),
    "l2_1s": MetricSpec("L2 @1 s (m)", 1.0, 3, True),
    "l2_2s": MetricSpec("L2 @2 s (m)", 1.0, 3, True),
    "l2_3s": MetricSpec("L2 @3 s (m)", 1.0, 3, True),
    "l2_5s": MetricSpec("L2 @5 s (m)", 1.0, 3, True),
    "plan_ade": MetricSpec("Plan ADE (m)", 1.0, 3, True),
}
#: Prediction metrics (no prefix; the same for every plan of a run).
PREDICTION_METRICS = {
    "min_ade": MetricSpec("minADE (m)", 1.0, 3, True),
    "min_fde": MetricSpec("minFDE (m)", 1.0, 3, True),
    "occ_auc": MetricSpec("Occ. AUC (%)", 100.0, 1, False),
    "occ_iou": MetricSpec("Occ. soft IoU (%)", 100.0, 1, False),
}
#: Closed-loop metrics (prefixed ``cl.`` for the refined plan, ``cl_raw.`` for the raw one), one
#: value per scenario (:func:`hpp.sim.log_replay.simulate_log_replay`'s record).
CLOSED_LOOP_METRICS = {
    "success": MetricSpec("Success (%)", 100.0, 1, False),
    "collision": MetricSpec("Collision (%)", 100.0, 1, True),
    "off_route": MetricSpec("Off route (%)", 100.0, 1, True),
    "progress": MetricSpec("Progress (m)", 1.0, 2, False),
    "pos_err_3s": MetricSpec("Pos. err. @3 s (m)", 1.0, 2, True),
    "pos_err_5s": MetricSpec("Pos. err. @5 s (m)", 1.0, 2, True),
    "pos_err_8s": MetricSpec("Pos. err. @8 s (m)", 1.0, 2, True),
}
CLOSED_LOOP_RECORD_KEYS = {
    "success": "success",
    "collision": "collision",
    "off_route": "off_route",
    "progress": "progress_m",
    "pos_err_3s": "pos_err_3s",
    "pos_err_5s": "pos_err_5s",
    "pos_err_8s": "pos_err_8s",
}
#: Table 11's collision horizons (s) and the L2 horizons of all tables.
COLLISION_SECONDS = (1.0, 2.0, 3.0)
L2_SECONDS = (1.0, 2.0, 3.0, 5.0)
PLAN_PREFIXES = ("raw", "refined")
CLOSED_LOOP_PREFIXES = {"cl": "refined", "cl_raw": "raw"}


def metric_spec(key: str) -> MetricSpec:
    """The :class:`MetricSpec` of a metric key: ``raw.<plan metric>``, ``refined.<plan
    metric>``, ``<prediction metric>``, ``cl.<closed-loop metric>`` or ``cl_raw.<...>``."""
    prefix, _, name = key.partition(".")
    if not name and prefix in PREDICTION_METRICS:
        return PREDICTION_METRICS[prefix]
    if prefix in PLAN_PREFIXES and name in PLAN_METRICS:
        return PLAN_METRICS[name]
    if prefix in CLOSED_LOOP_PREFIXES and name in CLOSED_LOOP_METRICS:
        return CLOSED_LOOP_METRICS[name]
    raise StudyError(
        f"unknown metric {key!r}: use raw.<m> / refined.<m> with m in {list(PLAN_METRICS)}, "
        f"one of {list(PREDICTION_METRICS)}, or cl.<m> / cl_raw.<m> with m in {list(CLOSED_LOOP_METRICS)}"
    )

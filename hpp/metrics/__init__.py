"""Evaluation metrics of HPP: functional forms (numpy or torch in, Python float out) and one
torchmetrics ``Metric`` per metric (summed / concatenated states, DDP-reducible).

See ``hpp/metrics/README.md`` for the table metric -> function/class -> reference -> test.
"""
from hpp.metrics.carla import DrivingScore, RouteRecord, driving_score, infraction_score
from hpp.metrics.closed_loop import ClosedLoopMetrics, closed_loop_statistics
from hpp.metrics.motion import (
    JointADE,
    JointFDE,
    MinADE,
    MinFDE,
    OverlapRate,
    WaymoMotionMetrics,
    classify_trajectory,
    joint_ade,
    joint_fde,
    min_ade,
    min_fde,
    overlap_flags,
    top_mode_ade_fde,
    waymo_motion_metrics,
    waymo_speed_scale,
)
from hpp.metrics.nuscenes import (
    VPQ,
    NuScenesPlanningMetric,
    OccupancyIoU,
    ViP3DMotion,
    box_collision_steps,
    crop_slices,
    nuscenes_planning,
    occupancy_iou,
    vpq,
)
from hpp.metrics.occupancy_flow import (
    FlowEPE,
    OccupancyAUC,
    OccupancyFlowMetrics,
    SoftIoU,
    flow_epe,
    flow_warp,
    occupancy_auc,
    occupancy_flow_metrics,
    soft_iou,
)
from hpp.metrics.planning import (
    CollisionRate,
    Dynamics,
    FlagRate,
    MissRate,
    OccupancyCollisionRate,
    PlanL2At,
    circle_collision,
    dynamics,
    occupancy_collision,
    off_route,
    plan_l2_at,
    plan_miss,
    red_light_violation,
)

__all__ = [
    "occupancy_auc", "soft_iou", "flow_epe", "flow_warp", "occupancy_flow_metrics",
    "OccupancyAUC", "SoftIoU", "FlowEPE", "OccupancyFlowMetrics",
    "min_ade", "min_fde", "joint_ade", "joint_fde", "top_mode_ade_fde", "waymo_motion_metrics",
    "waymo_speed_scale", "classify_trajectory", "overlap_flags",
    "MinADE", "MinFDE", "JointADE", "JointFDE", "WaymoMotionMetrics", "OverlapRate",
    "circle_collision", "occupancy_collision", "plan_miss", "plan_l2_at", "off_route",
    "red_light_violation", "dynamics",
    "CollisionRate", "OccupancyCollisionRate", "MissRate", "PlanL2At", "FlagRate", "Dynamics",
    "nuscenes_planning", "box_collision_steps", "NuScenesPlanningMetric", "occupancy_iou", "vpq",
    "crop_slices", "OccupancyIoU", "VPQ", "ViP3DMotion",
    "driving_score", "infraction_score", "RouteRecord", "DrivingScore",
    "closed_loop_statistics", "ClosedLoopMetrics",
]

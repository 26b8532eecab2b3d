"""What the refinement is given besides the plan: :class:`RefineContext` and :class:`GridGeometry`.

One typed, frozen record of the hybrid predictions and the scene (every field optional: a
missing input drops its cost terms), built from explicit tensors or from an
:class:`hpp.data.batch.HPPBatch` and the network's predictions (:meth:`RefineContext.from_batch`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any, Mapping

import torch


@dataclass(frozen=True)
class GridGeometry:
    """Where the occupancy grid sits (convention of :mod:`hpp.config`).

    Attributes:
        occupancy_frames: future step (1-based, in plan steps) of each occupancy frame.
        pixels_per_meter: grid resolution.
        ego_row, ego_col: the ego's cell.
    """

    occupancy_frames: tuple[int, ...] = (5, 10, 15, 20, 25, 30, 35, 40, 45, 50)
    pixels_per_meter: float = 2.0
    ego_row: int = 64
    ego_col: int = 64

    @classmethod
    def from_data_config(cls, data_cfg: Any) -> "GridGeometry":
        """From a :class:`hpp.config.DataConfig`."""
        return cls(
            tuple(data_cfg.occupancy_frames),
            float(data_cfg.pixels_per_meter),
            int(data_cfg.ego_row),
            int(data_cfg.ego_col),
        )

    @property
    def cell_area(self) -> float:
        """m^2 of one cell."""
        return 1.0 / (self.pixels_per_meter * self.pixels_per_meter)


@dataclass(frozen=True)
class RefineContext:
    """Inputs of :func:`hpp.refine.refine_plan` besides the plan (ego frame at the current step).

    Attributes:
        predictions: ``(B, N_A, M, T_pred, 2)`` marginal mode means; slot 0 (the ego) is ignored.
        scores: ``(B, N_A, M)`` mode probabilities or logits (``RefineConfig.scores_are_logits``).
        sigmas: ``(B, N_A, M, T_pred, 2)`` the modes' GMM standard deviations along x and y
            (eq. 8; ``exp`` of the network's log sigma). ``None``: ``RefineConfig.sigma_motion``.
        agent_valid: ``(B, N_A)`` bool.
        agent_boxes: ``(B, N_A, 5)`` [x, y, heading, length, width] of every agent now (the
            occupancy at t = 0 and each agent's footprint in its mode field); ``None``: no
            current frame, point agents.
        agent_occupies: ``(B, N_A)`` bool, the agents that count in the joint occupancy
            (default: the valid ones).
        occupancy: ``(B, T_occ, H, W)`` joint occupancy probabilities (grid:
            :class:`GridGeometry`).
        agent_occupancy: ``(B, T_occ, H, W, N_A)`` the per-agent (marginal-conditioned)
            occupancy O^A the joint one is the max of, or None; lets the refinement leave out
            single agents (``RefineConfig.ignore_followers``).
        route: ``(B, R, 5)`` [x, y, heading, curvature, s]; route_valid ``(B, R)`` bool;
            route_speed_limit ``(B, R)`` m/s (0 = unknown).
        route_stop_s: ``(B,)`` red-light stop line arc length; route_stop_valid ``(B,)`` bool.
        ego_status: ``(B, 5)`` [vx, vy, speed, acceleration, yaw_rate]: the MPC's initial state
            (``None``: speed from the plan's first step, no acceleration / yaw rate).
        ego_size: ``(B, 2)`` [length, width] of the ego (its footprint); ``None``:
            ``RefineConfig.ego_length / ego_width``.
    """

    predictions: torch.Tensor | None = None
    scores: torch.Tensor | None = None
    sigmas: torch.Tensor | None = None
    agent_valid: torch.Tensor | None = None
    agent_boxes: torch.Tensor | None = None
    agent_occupies: torch.Tensor | None = None
    occupancy: torch.Tensor | None = None
    agent_occupancy: torch.Tensor | None = None
    route: torch.Tensor | None = None
    route_valid: torch.Tensor | None = None
    route_speed_limit: torch.Tensor | None = None
    route_stop_s: torch.Tensor | None = None
    route_stop_valid: torch.Tensor | None = None
    ego_status: torch.Tensor | None = None
    ego_size: torch.Tensor | None = None

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The fields that are set."""
        return tuple(v for v in (getattr(self, f.name) for f in fields(self)) if v is not None)

    def replace(self, **changes: Any) -> "RefineContext":
        return replace(self, **changes)

    def to(self, device: torch.device | str) -> "RefineContext":
        return replace(
            self,
            **{f.name: getattr(self, f.name).to(device) for f in fields(self) if getattr(self, f.name) is not None},
        )

    def select(self, index: torch.Tensor | slice) -> "RefineContext":
        """The samples ``index`` of every field (all are batch-first)."""
        return replace(
            self, **{f.name: getattr(self, f.name)[index] for f in fields(self) if getattr(self, f.name) is not None}
        )

    @classmethod
    def from_batch(
        cls,
        batch: Any,
        predictions: Mapping[str, Any] | Any | None = None,
        occupancy_types: tuple[int, ...] | None = None,
    ) -> "RefineContext":
        """From an :class:`hpp.data.batch.HPPBatch` (agents now, route, ego status) and the
        network's predictions (a mapping or object with ``predictions`` (or ``trajectories``,
        as :class:`hpp.inference.Prediction`), ``scores``, ``sigmas``, ``occupancy`` and
        ``agent_occupancy``, any of them missing). ``occupancy_types``: agent types that count in
        the joint occupancy (``DataConfig.occupancy_types``; ``None``: every valid agent)."""
        from hpp.data.batch import AGENT_FEATURES

        def get(name: str):
            if predictions is None:
                return None
            if isinstance(predictions, Mapping):
                return predictions.get(name)
            return getattr(predictions, name, None)

        now = batch.agent_history[:, :, -1]
        col = AGENT_FEATURES.index
        heading = torch.atan2(now[..., col("sin_heading")], now[..., col("cos_heading")])
        boxes = torch.stack(
            (now[..., col("x")], now[..., col("y")], heading, now[..., col("length")], now[..., col("width")]), -1
        )
        valid = batch.agent_valid.bool() & batch.agent_history_valid[:, :, -1].bool()
        occupies = valid
        if occupancy_types is not None:
            table = torch.zeros(
                max(max(occupancy_types), int(batch.agent_type.max())) + 1, dtype=torch.bool, device=valid.device
            )
            table[list(occupancy_types)] = True
            occupies = valid & table[batch.agent_type.long()]
        modes = get("predictions")
        modes = get("trajectories") if modes is None else modes
        return cls(
            predictions=modes,
            scores=get("scores"),
            sigmas=get("sigmas"),
            agent_valid=batch.agent_valid,
            agent_boxes=boxes,
            agent_occupies=occupies,
            occupancy=get("occupancy"),
            agent_occupancy=get("agent_occupancy"),
            route=batch.route,
            route_valid=batch.route_valid,
            route_speed_limit=batch.route_speed_limit,
            route_stop_s=batch.route_stop_s,
            route_stop_valid=batch.route_stop_valid,
            ego_status=batch.ego_status,
            ego_size=boxes[:, 0, 3:5],
        )

"""L_plan = L2 distance of the plan to the logged ego future (paper Sec. III-F).

Our addition: the Ego Planner also outputs a heading per step (the refinement and the
simulator use it), so an optional term penalises ``1 - cos`` of the heading error; with
``heading_weight = 0`` the loss is exactly the paper's.
"""

from __future__ import annotations

import torch
from torch import nn


class PlanLoss(nn.Module):
    """Mean Euclidean distance over valid steps (+ ``heading_weight`` · mean(1 − cos Δψ)).

    Args:
        heading_weight: weight of the heading term (used when plan and target carry a heading).
    """

    def __init__(self, heading_weight: float = 0.0):
        super().__init__()
        self.heading_weight = heading_weight

    def forward(self, plan: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """
        Args:
            plan: ``(B, T, 2)`` planned positions, or ``(B, T, 3)`` with heading.
            target: ``(B, T, 2)`` logged ego positions, or ``(B, T, 3)`` with heading.
            valid: ``(B, T)`` bool.
        """
        if not bool(valid.any()):
            return plan.sum() * 0.0
        dist = (plan[..., :2] - target[..., :2]).norm(dim=-1)
        loss = (dist * valid).sum() / valid.sum()
        if self.heading_weight > 0 and plan.shape[-1] > 2 and target.shape[-1] > 2:
            heading_error = 1 - torch.cos(plan[..., 2] - target[..., 2])
            loss = loss + self.heading_weight * (heading_error * valid).sum() / valid.sum()
        return loss

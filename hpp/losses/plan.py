"""L_plan = L2 distance of the plan to the logged ego future (paper Sec. III-F)."""
from __future__ import annotations

import torch
from torch import nn


class PlanLoss(nn.Module):
    """Mean Euclidean distance over valid steps of samples with any valid step."""

    def forward(self, plan: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """
        Args:
            plan: ``(B, T, 2)`` planned positions (extra channels such as heading are ignored).
            target: ``(B, T, 2)`` logged ego positions.
            valid: ``(B, T)`` bool.
        """
        if not bool(valid.any()):
            return plan.sum() * 0.0
        dist = (plan[..., :2] - target[..., :2]).norm(dim=-1)
        return (dist * valid).sum() / valid.sum()

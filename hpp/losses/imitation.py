"""L_IL: GMM negative log-likelihood of the positive mode plus mode-score cross-entropy.

Paper Sec. III-F: for each agent the positive mode m̂ is the one with the closest final
displacement (FDE) to the ground truth; the loss is
``log σx + log σy + ½((Δx/σx)² + (Δy/σy)²)`` over the valid future steps of that mode, plus a
cross-entropy on the mode scores with m̂ as the label (the paper's ``-log p`` term). The FDE is
taken at each agent's last valid future step, so agents whose log ends early still get a label.
log σ is clamped to ``[log_sigma_min, log_sigma_max]`` for stability (GameFormer uses [-2, 2]).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def last_valid_index(valid: torch.Tensor) -> torch.Tensor:
    """``(..., T)`` bool → ``(...)`` int64 index of the last True step (0 when none)."""
    steps = torch.arange(valid.shape[-1], device=valid.device)
    return torch.where(valid, steps, torch.zeros_like(steps)).amax(dim=-1)


def positive_mode(trajectories: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mode with the smallest displacement at the last valid step.

    Args:
        trajectories: ``(B, N, M, T, 2)``; target ``(B, N, T, 2)``; valid ``(B, N, T)``.
    Returns: ``(B, N)`` int64.
    """
    last = last_valid_index(valid)  # (B, N)
    index = last[:, :, None, None, None].expand(-1, -1, trajectories.shape[2], 1, 2)
    final_pred = trajectories.gather(3, index).squeeze(3)  # (B, N, M, 2)
    final_true = target.gather(2, last[:, :, None, None].expand(-1, -1, 1, 2))  # (B, N, 1, 2)
    return (final_pred - final_true).norm(dim=-1).argmin(dim=-1)


class ImitationLoss(nn.Module):
    """GMM NLL of the closest-FDE mode + CE on scores, mean over agents with a valid future.

    Args:
        score_weight: weight of the cross-entropy term.
        log_sigma_min, log_sigma_max: clamp of the predicted log σ.
    """

    def __init__(self, score_weight: float = 1.0, log_sigma_min: float = -2.0, log_sigma_max: float = 2.0):
        super().__init__()
        self.score_weight = score_weight
        self.log_sigma_min = log_sigma_min
        self.log_sigma_max = log_sigma_max

    def forward(
        self,
        trajectories: torch.Tensor,
        log_sigma: torch.Tensor,
        score_logits: torch.Tensor,
        target: torch.Tensor,
        target_valid: torch.Tensor,
        agent_mask: torch.Tensor,
    ) -> torch.Tensor:
        """
        Args:
            trajectories: ``(B, N, M, T, 2)`` mode means.
            log_sigma: ``(B, N, M, T, 2)`` log standard deviations (x, y).
            score_logits: ``(B, N, M)``.
            target: ``(B, N, T, 2)`` ground-truth positions.
            target_valid: ``(B, N, T)`` bool.
            agent_mask: ``(B, N)`` bool, agents that are supervised (padding False).
        """
        valid = target_valid & agent_mask[..., None]
        has_future = valid.any(dim=-1)  # (B, N)
        if not bool(has_future.any()):
            return trajectories.sum() * 0.0
        best = positive_mode(trajectories, target, valid)
        pick = best[:, :, None, None, None].expand(-1, -1, 1, *trajectories.shape[3:])
        mean = trajectories.gather(2, pick).squeeze(2)  # (B, N, T, 2)
        log_std = log_sigma.gather(2, pick).squeeze(2).clamp(self.log_sigma_min, self.log_sigma_max)
        delta = (target - mean) / log_std.exp()
        nll = log_std.sum(-1) + 0.5 * delta.pow(2).sum(-1)  # (B, N, T)
        nll = (nll * valid).sum(-1) / valid.sum(-1).clamp(min=1)
        ce = F.cross_entropy(score_logits[has_future], best[has_future], reduction="none")
        return nll[has_future].mean() + self.score_weight * ce.mean()

"""L_col: the level-k interaction loss (paper Sec. III-F, after GameFormer).

For each agent i, mode m and step t the loss is ``max over other agents j and their modes of
1(D < d_col) / (1 + D)`` with D the distance between i's level-k mode and j's level-(k−1)
mode; minimising it pushes each agent's trajectories away from the others' previous-level
policies. It is averaged (the paper sums; a mean keeps the weight independent of N_A, M, T)
over valid agents i, modes and steps. Level k = 0 has no previous level and gets no L_col.
The previous level is detached, as in GameFormer: agent i reacts to j's policy, it does not
move j's policy.
"""
from __future__ import annotations

import torch
from torch import nn


class InteractionLoss(nn.Module):
    """Args: collision_distance: d_col in metres."""

    def __init__(self, collision_distance: float = 3.0):
        super().__init__()
        self.collision_distance = collision_distance

    def forward(self, current: torch.Tensor, previous: torch.Tensor, agent_mask: torch.Tensor) -> torch.Tensor:
        """
        Args:
            current: ``(B, N, M, T, 2)`` level-k trajectories.
            previous: ``(B, N, M, T, 2)`` level-(k−1) trajectories.
            agent_mask: ``(B, N)`` bool valid agents.
        """
        batch, agents, modes, steps, _ = current.shape
        previous = previous.detach()
        # (B, N_i, M_i, T, N_j, M_j): every mode of i against every mode of every j.
        dist = (current[:, :, :, :, None, None, :]
                - previous.permute(0, 3, 1, 2, 4)[:, None, None]).norm(dim=-1)
        other = agent_mask[:, None, :] & ~torch.eye(agents, dtype=torch.bool, device=current.device)[None]
        close = (dist < self.collision_distance) & other[:, :, None, None, :, None]
        penalty = torch.where(close, 1.0 / (1.0 + dist), torch.zeros_like(dist))
        worst = penalty.flatten(-2).amax(dim=-1)  # (B, N, M, T)
        weight = agent_mask[:, :, None, None].expand_as(worst)
        return (worst * weight).sum() / weight.sum().clamp(min=1)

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

        The max of ``1(D < d_col) / (1 + D)`` over the others' modes is attained at the nearest
        one, so the nearest mode of another agent is found first without autograd (squared
        distances over every pair, ``(B, N, M, T, N M)``), and the distance with its gradient is
        computed for that pair only: the same value and gradient as the penalty over every pair
        (whose max passes the gradient to its argmax), without keeping the pairwise tensors for
        the backward pass (they dominated a training step with N_A = 33 and T = 80).
        """
        batch, agents, modes, steps, _ = current.shape
        previous = previous.detach()
        # (B, T, N_j M_j, 2): every mode of every agent j at each step.
        others = previous.permute(0, 3, 1, 2, 4).reshape(batch, steps, agents * modes, 2)
        other = agent_mask[:, None, :] & ~torch.eye(agents, dtype=torch.bool, device=current.device)[None]
        other_modes = other[:, :, :, None].expand(-1, -1, -1, modes).reshape(batch, agents, 1, 1, agents * modes)
        with torch.no_grad():
            # (B, N_i, M_i, T, N_j M_j): every mode of i against every mode of every j.
            # x and y apart: a sum over a last dim of 2 is a slow reduction on the CPU (~5x
            # these three element-wise ops); the values are the same (dx^2 + dy^2).
            mine = current.detach()[:, :, :, :, None, :]
            dx = mine[..., 0] - others[:, None, None, :, :, 0]
            dy = mine[..., 1] - others[:, None, None, :, :, 1]
            d2 = dx.mul_(dx).add_(dy.mul_(dy))
            nearest = d2.masked_fill_(~other_modes, float("inf")).argmin(dim=-1)  # (B, N, M, T)
        b_index = torch.arange(batch, device=current.device)[:, None, None, None]
        t_index = torch.arange(steps, device=current.device)[None, None, None, :]
        partner = others[b_index, t_index, nearest]  # (B, N, M, T, 2)
        dist = (current - partner).norm(dim=-1)
        close = (dist < self.collision_distance) & other.any(-1)[:, :, None, None]
        worst = torch.where(close, 1.0 / (1.0 + dist), torch.zeros_like(dist))  # (B, N, M, T)
        weight = agent_mask[:, :, None, None].expand_as(worst)
        return (worst * weight).sum() / weight.sum().clamp(min=1)

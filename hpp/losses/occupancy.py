"""L_occ = top-k BCE + λ_Dice · Dice (paper Sec. III-F "Modular Objectives", after UniAD).

Applied to the marginal-conditioned occupancy O^A and to every scale's attention mask M.
Following the official code, the BCE keeps only the ``topk_ratio`` (0.25) largest per-pixel
losses of each (sample, agent, frame) mask, which focuses the loss on the rare occupied cells
and the hard negatives around them; the Dice term uses smoothing 1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def topk_bce(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, topk_ratio: float) -> torch.Tensor:
    """Mean over valid masks of the mean of each mask's top-k per-pixel BCE values.

    Args:
        logits: ``(K, P)`` one mask per row, P pixels.
        target: ``(K, P)`` binary.
        valid: ``(K,)`` bool, which masks count.
        topk_ratio: fraction of pixels kept per mask (``k = max(1, round(ratio * P))``).
    """
    if not bool(valid.any()):
        return logits.sum() * 0.0
    per_pixel = F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype), reduction="none")
    k = max(1, int(round(topk_ratio * logits.shape[-1])))
    per_mask = per_pixel.topk(k, dim=-1, sorted=False).values.mean(dim=-1)
    return per_mask[valid].mean()


def dice_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, smooth: float = 1.0) -> torch.Tensor:
    """Mean over valid masks of ``1 - (2 Σ p g + s) / (Σ p + Σ g + s)`` with ``p = σ(logits)``.

    Shapes as in :func:`topk_bce`.
    """
    if not bool(valid.any()):
        return logits.sum() * 0.0
    prob = logits.sigmoid()
    target = target.to(prob.dtype)
    numerator = 2 * (prob * target).sum(-1) + smooth
    denominator = prob.sum(-1) + target.sum(-1) + smooth
    return (1 - numerator / denominator)[valid].mean()


class OccupancyLoss(nn.Module):
    """Top-k BCE + λ_Dice · Dice on per-agent occupancy.

    Args:
        dice_weight: λ_Dice (paper: 5).
        topk_ratio: fraction of pixels in the BCE (official code: 0.25).
    """

    def __init__(self, dice_weight: float = 5.0, topk_ratio: float = 0.25):
        super().__init__()
        self.dice_weight = dice_weight
        self.topk_ratio = topk_ratio

    def forward(self, logits: torch.Tensor, target: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
        """
        Args:
            logits: ``(B, T, H, W, N_A)`` per-agent occupancy logits (any resolution).
            target: ``(B, T, H', W', N_A)`` binary ground truth; max-pooled to the logits'
                resolution when coarser (a cell is occupied if any fine cell inside is).
            agent_valid: ``(B, N_A)`` bool, padded agents are excluded; or ``(B, T, N_A)``, which
                (agent, frame) masks count.
        """
        target = downsample_occupancy(target, logits.shape[2:4]).to(logits.dtype)
        batch, frames, height, width, agents = logits.shape
        flat_logits = logits.permute(0, 4, 1, 2, 3).reshape(batch * agents * frames, height * width)
        flat_target = target.permute(0, 4, 1, 2, 3).reshape(batch * agents * frames, height * width)
        if agent_valid.dim() == 2:
            agent_valid = agent_valid[:, None, :].expand(batch, frames, agents)
        valid = agent_valid.permute(0, 2, 1).reshape(-1)
        return topk_bce(flat_logits, flat_target, valid, self.topk_ratio) + self.dice_weight * dice_loss(
            flat_logits, flat_target, valid
        )


def downsample_occupancy(target: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, T, H, W, N)`` occupancy → ``(B, T, h, w, N)`` by max-pooling (H, W multiples of h, w)."""
    height, width = target.shape[2:4]
    if (height, width) == tuple(size):
        return target
    if height % size[0] or width % size[1]:
        raise ValueError(f"occupancy of {height}x{width} cannot be pooled to {size[0]}x{size[1]}")
    batch, frames, _, _, agents = target.shape
    grid = target.permute(0, 1, 4, 2, 3).reshape(batch * frames * agents, 1, height, width).float()
    pooled = F.max_pool2d(grid, kernel_size=(height // size[0], width // size[1]))
    return pooled.reshape(batch, frames, agents, size[0], size[1]).permute(0, 1, 3, 4, 2)


class PooledOccupancy:
    """A ``(B, T, H, W, N)`` occupancy target and its max-pooled versions, each resolution
    computed once and from the finest one already pooled that it divides (max of maxes is the
    max), as boolean ``any`` over the blocks: the per-agent target of the Waymo grid
    (256 x 256 x 33 agents x 8 frames) is pooled several times per step (O^A and every mask
    scale), and a float ``max_pool2d`` of it would first copy it to float32.

    ``at((h, w))`` returns the same values as :func:`downsample_occupancy` (as bool for a bool
    target) and raises the same error when ``(h, w)`` does not divide the grid.
    """

    def __init__(self, target: torch.Tensor):
        self.cache: dict[tuple[int, int], torch.Tensor] = {tuple(target.shape[2:4]): target}

    def at(self, size: tuple[int, int] | torch.Size) -> torch.Tensor:
        size = (int(size[0]), int(size[1]))
        if size in self.cache:
            return self.cache[size]
        # The smallest cached grid the requested one divides (the finest is always a candidate).
        sources = [hw for hw in self.cache if hw[0] % size[0] == 0 and hw[1] % size[1] == 0]
        if not sources:
            full = max(self.cache)
            raise ValueError(f"occupancy of {full[0]}x{full[1]} cannot be pooled to {size[0]}x{size[1]}")
        src_hw = min(sources)
        src = self.cache[src_hw]
        if src.dtype == torch.bool:
            b, t, h, w, n = src.shape
            fh, fw = h // size[0], w // size[1]
            # As bytes: amax over uint8 is vectorised, bool ``any`` over these small dims is
            # not (1.6 vs 7.6 ms for the womd_small batch-8 target); same values.
            blocks = src.reshape(b, t, size[0], fh, size[1], fw, n).view(torch.uint8)
            pooled = blocks.amax(dim=3).amax(dim=4).bool()
        else:
            pooled = downsample_occupancy(src, size)
        self.cache[size] = pooled
        return pooled

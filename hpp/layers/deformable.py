"""Multi-head deformable cross-attention (BEVFormer/Deformable-DETR style) for Mode2Occ."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class DeformableCrossAttention(nn.Module):
    """Each query samples ``num_points`` learned offsets around each of its ``num_refs``
    reference points in a ``(B, Dv, h, w)`` feature map, per head, and sums the bilinear samples
    with softmax weights (over refs x points).

    ``forward(query (B, Q, D), value (B, Dv, h, w), ref (B, Q, R, 2))``; ``ref`` in
    ``grid_sample`` normalised coordinates (x = column, y = row, ``align_corners=False``).
    Offsets are predicted in decode-grid cells (scaled by ``offset_scale``).
    """

    def __init__(
        self, dim: int, value_dim: int, num_heads: int, num_refs: int, num_points: int, offset_scale: float = 2.0
    ):
        super().__init__()
        self.num_heads = num_heads
        self.num_refs = num_refs
        self.num_points = num_points
        self.offset_scale = offset_scale
        self.value_proj = nn.Conv2d(value_dim, dim, 1)
        self.offsets = nn.Linear(dim, num_heads * num_refs * num_points * 2)
        self.weights = nn.Linear(dim, num_heads * num_refs * num_points)
        self.out_proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.offsets.weight)
        # Initial sampling pattern: a ring of points, rotated per head (Deformable DETR).
        ang = torch.arange(num_heads * num_points, dtype=torch.float32) * (2 * math.pi / (num_heads * num_points))
        ring = torch.stack((ang.cos(), ang.sin()), -1).view(num_heads, 1, num_points, 2)
        radius = torch.arange(1, num_points + 1, dtype=torch.float32).view(1, 1, num_points, 1) / num_points
        init = (ring * radius).expand(num_heads, num_refs, num_points, 2)
        with torch.no_grad():
            self.offsets.bias.copy_(init.reshape(-1))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, query: torch.Tensor, value: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        b, nq, d = query.shape
        h, r, p = self.num_heads, self.num_refs, self.num_points
        hv, wv = value.shape[-2:]
        v = self.value_proj(value).reshape(b * h, d // h, hv, wv)
        norm = value.new_tensor([2.0 / wv, 2.0 / hv]) * self.offset_scale
        off = self.offsets(query).view(b, nq, h, r, p, 2) * norm
        loc = ref.view(b, nq, 1, r, 1, 2) + off
        loc = loc.permute(0, 2, 1, 3, 4, 5).reshape(b * h, nq, r * p, 2)
        sampled = F.grid_sample(v, loc, mode="bilinear", padding_mode="zeros", align_corners=False)
        attn = self.weights(query).view(b, nq, h, r * p).softmax(-1)
        attn = attn.permute(0, 2, 1, 3).reshape(b * h, 1, nq, r * p)
        out = (sampled * attn).sum(-1)  # (B h, Dh, Q)
        out = out.view(b, d, nq).transpose(1, 2)
        return self.out_proj(out)

"""PointNet-style set encoder with masked max-pooling (agent histories, map polylines, routes)."""

from __future__ import annotations

import torch
from torch import nn

from hpp.layers.embedding import MLP


def masked_max(x: torch.Tensor, valid: torch.Tensor, dim: int) -> torch.Tensor:
    """Max of ``x`` over ``dim`` among ``valid`` entries (``valid`` has ``x``'s shape without the
    feature axis); 0 where no entry is valid."""
    v = valid.unsqueeze(-1)
    neg = torch.finfo(x.dtype).min
    out = torch.where(v, x, torch.full_like(x, neg)).amax(dim=dim)
    return torch.where(v.any(dim=dim), out, torch.zeros_like(out))


class PointNetEncoder(nn.Module):
    """Two-stage PointNet (VectorNet sub-graph): ``h = MLP1(x)``; ``g = max h``;
    ``h2 = MLP2([h; g])``; ``out = LN(max h2)``.

    ``forward(x (..., P, F), valid (..., P)) -> (..., D)``; entries with no valid point give 0.
    """

    def __init__(self, in_dim: int, dim: int):
        super().__init__()
        self.mlp1 = MLP(in_dim, dim, dim, num_layers=2)
        self.mlp2 = MLP(2 * dim, dim, dim, num_layers=2)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        h = self.mlp1(x)
        g = masked_max(h, valid, dim=-2)
        h2 = self.mlp2(torch.cat((h, g.unsqueeze(-2).expand_as(h)), dim=-1))
        out = self.norm(masked_max(h2, valid, dim=-2))
        return out * valid.any(dim=-1, keepdim=True).to(out.dtype)

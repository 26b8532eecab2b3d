"""Positional embeddings and MLPs shared by the HPP modules."""

from __future__ import annotations

import math

import torch
from torch import nn


def sine_embed_2d(xy: torch.Tensor, num_feats: int, max_range: float, temperature: float = 10000.0) -> torch.Tensor:
    """Sinusoidal PE of 2-D positions (DETR-style, one half of the features per axis).

    Args:
        xy: ``(..., 2)`` positions in metres (ego frame).
        num_feats: output size (even, split equally between x and y).
        max_range: positions are scaled by ``2*pi / max_range`` so that [-max_range/2,
            max_range/2] spans one period of the slowest frequency.
    Returns:
        ``(..., num_feats)``.
    """
    half = num_feats // 2
    idx = torch.arange(half, dtype=xy.dtype, device=xy.device)
    dim_t = temperature ** (2 * torch.div(idx, 2, rounding_mode="floor") / half)
    scaled = xy * (2 * math.pi / max_range)
    px = scaled[..., 0:1] / dim_t
    py = scaled[..., 1:2] / dim_t
    px = torch.stack((px[..., 0::2].sin(), px[..., 1::2].cos()), dim=-1).flatten(-2)
    py = torch.stack((py[..., 0::2].sin(), py[..., 1::2].cos()), dim=-1).flatten(-2)
    return torch.cat((px, py), dim=-1)


class MLP(nn.Module):
    """``Linear -> ReLU -> (Dropout) -> ... -> Linear`` (no activation after the last layer)."""

    def __init__(
        self,
        in_dim: int,
        hidden_dim: int,
        out_dim: int,
        num_layers: int = 2,
        dropout: float = 0.0,
        final_norm: bool = False,
    ):
        super().__init__()
        dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
        layers: list[nn.Module] = []
        for i in range(num_layers):
            layers.append(nn.Linear(dims[i], dims[i + 1]))
            if i < num_layers - 1:
                layers.append(nn.ReLU(inplace=True))
                if dropout > 0:
                    layers.append(nn.Dropout(dropout))
        if final_norm:
            layers.append(nn.LayerNorm(out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class StepwiseLinear(nn.Module):
    """``MLP_{1:T}``: one independent linear map per horizon step, applied in one einsum.

    Input ``(B, T, N, D_in)`` -> ``(B, T, N, D_out)``; step ``t`` uses weight ``t``.
    """

    def __init__(self, steps: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(steps, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(steps, 1, out_dim))
        nn.init.xavier_uniform_(self.weight.view(steps * in_dim, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("btnd,tde->btne", x, self.weight) + self.bias

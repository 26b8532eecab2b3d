"""Swin-style window attention: W-MSA/SW-MSA blocks (BEV encoder) and the shifted-window
multi-head cross-attention (SW-MCA) of MS-OccFormer's local stage (paper Fig. 3b).

Grids are ``(B, h, w, C)`` channels-last. Grids whose size is not a multiple of the window are
zero-padded at the bottom/right; padded cells are never attended to as keys. Shifting rolls the
(padded) grid by ``-window//2`` before partitioning and back afterwards, with Swin's region mask
so that no window mixes cells that are not neighbours in the unrolled grid.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hpp.layers.attention import FFN, multihead_sdpa


def window_partition(x: torch.Tensor, ws: int) -> torch.Tensor:
    """``(B, Hp, Wp, C)`` -> ``(B * nW, ws*ws, C)`` (windows row-major, batch-major)."""
    b, hp, wp, c = x.shape
    x = x.view(b, hp // ws, ws, wp // ws, ws, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b * (hp // ws) * (wp // ws), ws * ws, c)


def window_reverse(x: torch.Tensor, ws: int, hp: int, wp: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`."""
    c = x.shape[-1]
    b = x.shape[0] // ((hp // ws) * (wp // ws))
    x = x.view(b, hp // ws, wp // ws, ws, ws, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, hp, wp, c)


def padded_size(h: int, w: int, ws: int) -> tuple[int, int]:
    return int(math.ceil(h / ws) * ws), int(math.ceil(w / ws) * ws)


def window_cell_mask(h: int, w: int, ws: int, shift: int) -> torch.Tensor:
    """Static cell-to-cell mask ``(nW, ws*ws, ws*ws)`` (True = attend) for a grid of ``h x w``
    cells padded to a multiple of ``ws`` and rolled by ``-shift``: Swin's shifted-window region
    mask, and padded cells are never keys."""
    hp, wp = padded_size(h, w, ws)
    region = torch.zeros(1, hp, wp, 1)
    if shift > 0:
        label = 0
        for hs in (slice(0, hp - ws), slice(hp - ws, hp - shift), slice(hp - shift, hp)):
            for wsl in (slice(0, wp - ws), slice(wp - ws, wp - shift), slice(wp - shift, wp)):
                region[:, hs, wsl, :] = label
                label += 1
    valid = torch.zeros(1, hp, wp, 1)
    valid[:, :h, :w] = 1.0
    if shift > 0:
        valid = torch.roll(valid, shifts=(-shift, -shift), dims=(1, 2))
    rw = window_partition(region, ws)[..., 0]  # (nW, L)
    vw = window_partition(valid, ws)[..., 0] > 0.5
    return (rw[:, :, None] == rw[:, None, :]) & vw[:, None, :]


class _Windowing(nn.Module):
    """Shared pad/roll/partition bookkeeping for a fixed grid size."""

    def __init__(self, grid_hw: tuple[int, int], window: int):
        super().__init__()
        h, w = grid_hw
        self.h, self.w = h, w
        self.ws = min(window, h, w)
        self.hp, self.wp = padded_size(h, w, self.ws)
        self.shift = self.ws // 2 if min(h, w) > self.ws else 0
        self.register_buffer("mask_plain", window_cell_mask(h, w, self.ws, 0), persistent=False)
        self.register_buffer("mask_shift", window_cell_mask(h, w, self.ws, self.shift), persistent=False)

    def to_windows(self, x: torch.Tensor, shifted: bool) -> torch.Tensor:
        if self.hp != self.h or self.wp != self.w:
            x = F.pad(x, (0, 0, 0, self.wp - self.w, 0, self.hp - self.h))
        if shifted and self.shift:
            x = torch.roll(x, shifts=(-self.shift, -self.shift), dims=(1, 2))
        return window_partition(x, self.ws)

    def from_windows(self, x: torch.Tensor, shifted: bool) -> torch.Tensor:
        x = window_reverse(x, self.ws, self.hp, self.wp)
        if shifted and self.shift:
            x = torch.roll(x, shifts=(self.shift, self.shift), dims=(1, 2))
        return x[:, : self.h, : self.w]

    def cell_mask(self, batch: int, shifted: bool) -> torch.Tensor:
        m = self.mask_shift if (shifted and self.shift) else self.mask_plain
        return m.repeat(batch, 1, 1)


class SwinBlock(nn.Module):
    """Swin transformer block (post-norm): (S)W-MSA + FFN on a ``(B, h, w, C)`` grid."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        ffn_dim: int,
        grid_hw: tuple[int, int],
        window: int,
        shifted: bool,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.win = _Windowing(grid_hw, window)
        self.shifted = shifted
        self.num_heads = num_heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)
        self.ffn = FFN(dim, ffn_dim, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        xw = self.win.to_windows(x, self.shifted)
        q, k, v = self.qkv(xw).chunk(3, dim=-1)
        out, _ = multihead_sdpa(
            q, k, v, self.num_heads, self.win.cell_mask(b, self.shifted), self.dropout if self.training else 0.0
        )
        out = self.win.from_windows(self.proj(out), self.shifted)
        return self.ffn(self.norm(x + self.drop(out)))


class SWMCABlock(nn.Module):
    """Shifted-window multi-head cross-attention (SW-MCA) + FFN, MS-OccFormer's local stage.

    Reading of the paper (Fig. 3b and its commented formula
    ``SW-MCA = SW-MSA(roll(Q), K, V, roll(M) * M_w)``): the grid queries are rolled (on shifted
    steps) and partitioned into windows; each window's cells attend, in one softmax, to the
    window's own cells (local joint interactions, Swin's window/shift mask ``M_w``) and to the
    marginal agent features ``H^t_traj`` (keys/values, masked per cell by the rolled learnable
    attention mask ``M``).

    ``forward(x (B, h, w, C), agents (B, N, Da), agent_mask (B, h, w, N) bool, shifted,
    agent_kv=None)``; ``agent_kv`` = :meth:`project_agents` of ``agents``, when the caller has
    it already (MS-OccFormer projects all frames at once).
    """

    def __init__(
        self,
        dim: int,
        agent_dim: int,
        num_heads: int,
        ffn_dim: int,
        grid_hw: tuple[int, int],
        window: int,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.win = _Windowing(grid_hw, window)
        self.num_heads = num_heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv_cell = nn.Linear(dim, 2 * dim)
        self.kv_agent = nn.Linear(agent_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)
        self.ffn = FFN(dim, ffn_dim, dropout)

    def project_agents(self, agents: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Agent keys and values ``(..., N, C)`` each of ``agents (..., N, Da)``."""
        ka, va = self.kv_agent(agents).chunk(2, dim=-1)
        return ka, va

    def forward(
        self,
        x: torch.Tensor,
        agents: torch.Tensor | None,
        agent_mask: torch.Tensor,
        shifted: bool,
        agent_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        b = x.shape[0]
        ka, va = self.project_agents(agents) if agent_kv is None else agent_kv  # (B, N, C)
        n = ka.shape[1]
        xw = self.win.to_windows(x, shifted)  # (B nW, L, C)
        nw = xw.shape[0] // b
        mw = self.win.to_windows(agent_mask.to(x.dtype), shifted) > 0.5  # (B nW, L, N)
        kc, vc = self.kv_cell(xw).chunk(2, dim=-1)
        ka = ka.unsqueeze(1).expand(b, nw, n, ka.shape[-1]).reshape(b * nw, n, -1)
        va = va.unsqueeze(1).expand(b, nw, n, va.shape[-1]).reshape(b * nw, n, -1)
        k = torch.cat((kc, ka), dim=1)
        v = torch.cat((vc, va), dim=1)
        mask = torch.cat((self.win.cell_mask(b, shifted), mw), dim=-1)
        out, _ = multihead_sdpa(self.q(xw), k, v, self.num_heads, mask, self.dropout if self.training else 0.0)
        out = self.win.from_windows(self.proj(out), shifted)
        return self.ffn(self.norm(x + self.drop(out)))

"""Shared pieces of the HPP modules: BEV grid geometry and the agent-wise marginal fusion of
eq. 2 (used by MS-OccFormer, GT-reasoning in GTFormer and the Ego Planner)."""

from __future__ import annotations

import torch
from torch import nn

from hpp.layers import MLP, StepwiseLinear, sine_embed_2d
from hpp.model.config import ModelConfig


def grid_cell_positions(cfg: ModelConfig, hw: tuple[int, int]) -> torch.Tensor:
    """Ego-frame (x, y) in metres of the cell centres of an ``h x w`` grid covering the data
    grid (``grid_height x grid_width`` pixels, convention of :mod:`hpp.config`): ``(h, w, 2)``."""
    h, w = hw
    sr = cfg.grid_height / h
    sc = cfg.grid_width / w
    rows = (torch.arange(h, dtype=torch.float32) + 0.5) * sr - 0.5
    cols = (torch.arange(w, dtype=torch.float32) + 0.5) * sc - 0.5
    x = (cfg.ego_row - rows) / cfg.pixels_per_meter
    y = (cfg.ego_col - cols) / cfg.pixels_per_meter
    return torch.stack(torch.meshgrid(x, y, indexing="ij"), dim=-1)


def to_grid_coords(xy: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """Projection P: ego-frame (x, y) metres -> ``grid_sample`` coordinates (x = column,
    y = row, in [-1, 1], ``align_corners=False``) of the data grid (and of any grid covering it)."""
    row = cfg.ego_row - xy[..., 0] * cfg.pixels_per_meter
    col = cfg.ego_col - xy[..., 1] * cfg.pixels_per_meter
    gx = (2 * col + 1) / cfg.grid_width - 1
    gy = (2 * row + 1) / cfg.grid_height - 1
    return torch.stack((gx, gy), dim=-1)


class MarginalFusion(nn.Module):
    """Agent-wise fusion of multi-modal policies (paper eq. 2, Fig. 3c):

    ``H = MLP_{1:T}( p^ . (Q^A_M + MLP(PE(y^))) + Q_A )``.

    ``forward(q_modes (B, N, M, D), traj (B, N, M, T', 2), score_logits (B, N, M),
    q_agent (B, N, D))``. With ``per_step`` (MS-OccFormer) the trajectory term is kept per
    horizon step and ``MLP_{1:T}`` is one linear map per step (then ReLU + a shared linear):
    output ``(B, T', N, D)``. Without (GT-reasoning tokens), the per-step trajectory
    encodings are max-pooled over time (GameFormer's trajectory encoder) and a shared MLP
    gives one token per agent: ``(B, N, D)``.
    ``score_scaling`` off: max over modes instead of the p^-weighted sum (official UniAD
    fusion). ``motion_fusion`` off: the ``MLP(PE(y^))`` term is dropped.
    """

    def __init__(self, cfg: ModelConfig, steps: int, per_step: bool, score_scaling: bool, motion_fusion: bool = True):
        super().__init__()
        d = cfg.d_model
        self.steps = steps
        self.per_step = per_step
        self.score_scaling = score_scaling
        self.motion_fusion = motion_fusion
        self.pe_range = cfg.pe_range_m
        if motion_fusion:
            self.traj_mlp = MLP(d, d, d)
        if per_step:
            self.step_mlp = StepwiseLinear(steps, d, d)
            self.out = nn.Linear(d, d)
        else:
            self.out = MLP(d, d, d)

    def forward(
        self, q_modes: torch.Tensor, traj: torch.Tensor, score_logits: torch.Tensor, q_agent: torch.Tensor
    ) -> torch.Tensor:
        x = q_modes.unsqueeze(3)  # (B, N, M, 1, D)
        if self.motion_fusion:
            h = self.traj_mlp(sine_embed_2d(traj, q_modes.shape[-1], self.pe_range))
            if not self.per_step:
                h = h.amax(dim=3, keepdim=True)
            x = x + h  # (B, N, M, T', D)
        if self.score_scaling:
            p = score_logits.softmax(dim=-1)[..., None, None]
            x = (p * x).sum(dim=2)
        else:
            x = x.amax(dim=2)  # (B, N, T', D)
        x = x + q_agent.unsqueeze(2)
        if self.per_step:
            b, n, t, d = x.shape
            x = x.expand(b, n, self.steps, d).transpose(1, 2)  # (B, T, N, D)
            return self.out(torch.relu(self.step_mlp(x)))
        return self.out(x[:, :, 0])

"""Scene encoder (paper Sec. III-B): visual part, producing the BEV queries Q_B.

:class:`BEVBackbone` is the plug-in interface: any module mapping the model inputs to
``Q_B (B, h, w, D)`` (channels-last) at ``cfg.decode_hw`` can be passed to
:class:`hpp.model.HPP` as ``bev_backbone``. For WOMD/CARLA (privileged perception)
:class:`RasterBEVEncoder` encodes ``bev_raster`` with a Swin-style encoder: a
``bev_stride x bev_stride`` patch-embedding stem to D channels, then ``bev_blocks`` Swin blocks
alternating W-MSA and SW-MSA. For nuScenes a camera backbone (BEVFormer-style) would implement
:class:`BEVBackbone` from multi-view images (the images are not part of ``HPPBatch``; such a
backbone reads them from extra entries of the inputs dict) and resample its BEV to
``decode_hw``; :class:`CameraBEVBackbone` marks that slot.
"""

from __future__ import annotations

import torch
from torch import nn

from hpp.layers import SwinBlock
from hpp.model.config import ModelConfig


class BEVBackbone(nn.Module):
    """Interface: ``forward(inputs: dict[str, Tensor]) -> Q_B (B, h, w, D)`` at ``cfg.decode_hw``."""

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError


class RasterBEVEncoder(BEVBackbone):
    """Swin-style encoder of the privileged BEV rasters (past occupancy + roadgraph)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.in_channels = cfg.in_channels
        self.decode_hw = cfg.decode_hw
        s = cfg.bev_stride
        h, w = cfg.decode_hw
        self.pad = (0, w * s - cfg.grid_width, 0, h * s - cfg.grid_height)
        self.stem = nn.Conv2d(cfg.in_channels, d, kernel_size=s, stride=s)
        self.norm = nn.LayerNorm(d)
        self.blocks = nn.ModuleList(
            SwinBlock(
                d, cfg.num_heads, cfg.ffn_dim, cfg.decode_hw, cfg.window, shifted=bool(i % 2), dropout=cfg.dropout
            )
            for i in range(cfg.bev_blocks)
        )

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        raster = inputs["bev_raster"]
        if raster.shape[1] != self.in_channels:
            raise ValueError(
                f"bev_raster has {raster.shape[1]} channels, the model expects "
                f"{self.in_channels} (ModelConfig.in_channels)"
            )
        if any(self.pad):
            raster = nn.functional.pad(raster, self.pad)
        x = self.norm(self.stem(raster).permute(0, 2, 3, 1))
        for blk in self.blocks:
            x = blk(x)
        return x


class CameraBEVBackbone(BEVBackbone):
    """Placeholder for a multi-view camera BEV encoder (BEVFormer-style, nuScenes): not
    implemented here; subclass :class:`BEVBackbone` and pass it as ``HPP(cfg, bev_backbone=...)``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.decode_hw = cfg.decode_hw

    def forward(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError(
            "camera BEV backbones are not part of this repository; "
            "supply one implementing hpp.model.bev_encoder.BEVBackbone"
        )

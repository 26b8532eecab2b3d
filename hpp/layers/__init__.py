"""Building blocks of the HPP network (attention, window attention, deformable attention,
PointNet set encoders, positional embeddings)."""

from hpp.layers.attention import (
    FFN,
    AttentionBlock,
    MultiHeadAttention,
    TransformerDecoderLayer,
    TransformerEncoderLayer,
    multihead_sdpa,
    unmask_empty_rows,
)
from hpp.layers.deformable import DeformableCrossAttention
from hpp.layers.embedding import MLP, StepwiseLinear, sine_embed_2d
from hpp.layers.pointnet import PointNetEncoder, masked_max
from hpp.layers.window import SwinBlock, SWMCABlock, window_cell_mask, window_partition, window_reverse

__all__ = [
    "FFN",
    "AttentionBlock",
    "MultiHeadAttention",
    "TransformerDecoderLayer",
    "TransformerEncoderLayer",
    "multihead_sdpa",
    "unmask_empty_rows",
    "DeformableCrossAttention",
    "MLP",
    "StepwiseLinear",
    "sine_embed_2d",
    "PointNetEncoder",
    "masked_max",
    "SwinBlock",
    "SWMCABlock",
    "window_cell_mask",
    "window_partition",
    "window_reverse",
]

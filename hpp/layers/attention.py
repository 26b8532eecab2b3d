"""Multi-head attention with safe boolean masks, and post-norm transformer blocks.

Mask convention everywhere in HPP: boolean, ``True`` = may attend. A query row whose every key
is masked attends to all keys instead (so ``softmax`` stays finite) and its output is zeroed;
this is how padded agents/polylines are kept from influencing valid outputs while the official
code's "un-mask rows that would be fully masked" rule is honoured for learned masks (see
:func:`unmask_empty_rows`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def unmask_empty_rows(mask: torch.Tensor) -> torch.Tensor:
    """Rows of ``mask`` (``(..., Lk)``, True = attend) that are all False become all True."""
    return mask | ~mask.any(dim=-1, keepdim=True)


def multihead_sdpa(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    num_heads: int,
    mask: torch.Tensor | None = None,
    dropout_p: float = 0.0,
) -> torch.Tensor:
    """Attention of already-projected ``q (B, Lq, D)``, ``k, v (B, Lk, D)`` split into heads.

    ``mask`` boolean broadcastable to ``(B, Lq, Lk)``. Returns ``(out (B, Lq, D), keep)`` where
    ``keep (B, Lq, 1)`` is False for rows with no allowed key (None without a mask); callers
    zero those rows after their output projection.
    """
    b, lq, d = q.shape
    lk = k.shape[1]
    h = num_heads
    qh = q.view(b, lq, h, d // h).transpose(1, 2)
    kh = k.view(b, lk, h, d // h).transpose(1, 2)
    vh = v.view(b, lk, h, d // h).transpose(1, 2)
    keep = None
    attn_mask = None
    if mask is not None:
        mask = mask.expand(b, lq, lk)
        keep = mask.any(dim=-1, keepdim=True)
        attn_mask = (mask | ~keep).unsqueeze(1)
    out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=attn_mask, dropout_p=dropout_p)
    return out.transpose(1, 2).reshape(b, lq, d), keep


class MultiHeadAttention(nn.Module):
    """Batch-first multi-head attention on :func:`~torch.nn.functional.scaled_dot_product_attention`.

    ``forward(q (B, Lq, D), k (B, Lk, Dk), v=None, mask=None)``; ``mask`` is boolean and
    broadcastable to ``(B, Lq, Lk)`` (True = attend). Query rows with no allowed key output 0.
    """

    def __init__(self, dim: int, num_heads: int, kdim: int | None = None, dropout: float = 0.0):
        super().__init__()
        kdim = dim if kdim is None else kdim
        if dim % num_heads:
            raise ValueError(f"dim {dim} not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.dropout = dropout
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(kdim, dim)
        self.v_proj = nn.Linear(kdim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def project_kv(self, k: torch.Tensor, v: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Key/value projections ``(..., Lk, D)`` of ``k`` (and ``v``, default ``k``), for callers
        that attend to the same memory many times (project once, pass as ``projected_kv``)."""
        return self.k_proj(k), self.v_proj(k if v is None else v)

    def forward(
        self,
        q: torch.Tensor,
        k: torch.Tensor | None,
        v: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        projected_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        kp, vp = self.project_kv(k, v) if projected_kv is None else projected_kv
        out, keep = multihead_sdpa(self.q_proj(q), kp, vp, self.num_heads, mask, self.dropout if self.training else 0.0)
        out = self.out_proj(out)
        if keep is not None:
            out = out * keep.to(out.dtype)
        return out


class FFN(nn.Module):
    """Residual feed-forward block: ``LN(x + Drop(W2 ReLU(W1 x)))``."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.lin1 = nn.Linear(dim, hidden)
        self.lin2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.drop(self.lin2(self.drop(F.relu(self.lin1(x))))))


class AttentionBlock(nn.Module):
    """Residual attention sub-block: ``LN(q + Drop(MHA(q, kv, mask)))``."""

    def __init__(self, dim: int, num_heads: int, kdim: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.attn = MultiHeadAttention(dim, num_heads, kdim, dropout)
        self.drop = nn.Dropout(dropout)
        self.norm = nn.LayerNorm(dim)

    def forward(
        self,
        q: torch.Tensor,
        kv: torch.Tensor | None,
        mask: torch.Tensor | None = None,
        projected_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        return self.norm(q + self.drop(self.attn(q, kv, mask=mask, projected_kv=projected_kv)))


class TransformerEncoderLayer(nn.Module):
    """Post-norm self-attention + FFN with a key padding mask ``(B, L)`` (True = valid)."""

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, dropout: float = 0.0):
        super().__init__()
        self.self_attn = AttentionBlock(dim, num_heads, dropout=dropout)
        self.ffn = FFN(dim, ffn_dim, dropout)

    def forward(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        mask = None if valid is None else valid[:, None, :]
        return self.ffn(self.self_attn(x, x, mask))


class TransformerDecoderLayer(nn.Module):
    """Vanilla post-norm decoder layer: self-attention, masked cross-attention, FFN.

    ``forward(q (B, Lq, D), memory (B, Lk, Dk), cross_mask broadcastable to (B, Lq, Lk))``;
    ``memory_kv`` = :meth:`project_memory` of it, when the caller has it already.
    """

    def __init__(self, dim: int, num_heads: int, ffn_dim: int, kdim: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.self_attn = AttentionBlock(dim, num_heads, dropout=dropout)
        self.cross_attn = AttentionBlock(dim, num_heads, kdim=kdim, dropout=dropout)
        self.ffn = FFN(dim, ffn_dim, dropout)

    def project_memory(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention keys/values of ``memory (..., Lk, Dk)`` -> two ``(..., Lk, D)``."""
        return self.cross_attn.attn.project_kv(memory)

    def forward(
        self,
        q: torch.Tensor,
        memory: torch.Tensor | None,
        cross_mask: torch.Tensor | None = None,
        memory_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        q = self.self_attn(q, q)
        q = self.cross_attn(q, memory, cross_mask, projected_kv=memory_kv)
        return self.ffn(q)

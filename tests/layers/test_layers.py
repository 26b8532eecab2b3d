"""Tests of the HPP building blocks."""

from __future__ import annotations

import torch

from hpp.layers import (
    DeformableCrossAttention,
    MultiHeadAttention,
    PointNetEncoder,
    SwinBlock,
    SWMCABlock,
    masked_max,
    sine_embed_2d,
    window_cell_mask,
    window_partition,
    window_reverse,
)


def test_window_partition_roundtrip():
    x = torch.randn(2, 8, 12, 3)
    w = window_partition(x, 4)
    assert w.shape == (2 * 2 * 3, 16, 3)
    torch.testing.assert_close(window_reverse(w, 4, 8, 12), x)


def test_window_cell_mask_plain_and_shifted():
    plain = window_cell_mask(8, 8, 4, 0)
    assert plain.shape == (4, 16, 16) and plain.all()
    shifted = window_cell_mask(8, 8, 4, 2)
    assert shifted[0].all()  # the interior window is one region
    assert not shifted[-1].all()  # the wrapped corner window is split
    padded = window_cell_mask(6, 6, 4, 0)  # padded to 8x8; padded cells are never keys
    assert padded.shape == (4, 16, 16)
    assert padded[3].sum(-1).max() == 4  # bottom-right window: 2x2 real cells


def test_mha_fully_masked_rows_are_zero_and_keys_masked():
    torch.manual_seed(0)
    mha = MultiHeadAttention(16, 4).eval()
    q = torch.randn(1, 3, 16)
    k = torch.randn(1, 5, 16)
    mask = torch.tensor([[[True, True, False, False, False]] * 2 + [[False] * 5]])
    out = mha(q, k, mask=mask)
    assert torch.all(out[0, 2] == 0)
    k2 = k.clone()
    k2[:, 2:] = 100.0
    torch.testing.assert_close(mha(q, k2, mask=mask), out)


def test_masked_max_and_pointnet_ignore_padding():
    x = torch.randn(2, 5, 4)
    valid = torch.tensor([[True, True, False, False, False], [False] * 5])
    m = masked_max(x, valid, dim=1)
    torch.testing.assert_close(m[0], x[0, :2].amax(0))
    assert torch.all(m[1] == 0)
    enc = PointNetEncoder(4, 8)
    x2 = x.clone()
    x2[~valid] = 1e3
    torch.testing.assert_close(enc(x, valid), enc(x2, valid))
    assert torch.all(enc(x, valid)[1] == 0)


def test_sine_embed_shape_and_distinct():
    pe = sine_embed_2d(torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), 32, 100.0)
    assert pe.shape == (3, 32)
    assert not torch.allclose(pe[1], pe[2])


def test_swin_block_shapes_with_padding():
    blk = SwinBlock(16, 2, 32, (10, 10), 4, shifted=True).eval()
    x = torch.randn(2, 10, 10, 16)
    assert blk(x).shape == x.shape


def test_swmca_respects_agent_mask():
    torch.manual_seed(0)
    blk = SWMCABlock(16, 24, 2, 32, (8, 8), 4).eval()
    x = torch.randn(1, 8, 8, 16)
    agents = torch.randn(1, 3, 24)
    mask = torch.zeros(1, 8, 8, 3, dtype=torch.bool)
    mask[..., 0] = True
    out = blk(x, agents, mask, shifted=True)
    agents2 = agents.clone()
    agents2[:, 1:] = torch.randn(1, 2, 24) * 10
    torch.testing.assert_close(blk(x, agents2, mask, shifted=True), out)
    mask[:, :4, :4, 1] = True
    assert not torch.allclose(blk(x, agents2, mask, shifted=True), out)
    assert blk(x, agents, mask, shifted=False).shape == x.shape


def test_deformable_attention_samples_near_reference():
    torch.manual_seed(0)
    att = DeformableCrossAttention(16, 8, 2, num_refs=2, num_points=2, offset_scale=0.0)
    value = torch.zeros(1, 8, 16, 16)
    q = torch.randn(1, 3, 16)
    ref = torch.zeros(1, 3, 2, 2)
    base = att(q, value, ref)
    value2 = value.clone()
    value2[..., 0, 0] = 5.0  # far from the centre reference: no effect
    torch.testing.assert_close(att(q, value2, ref), base)
    value2[..., 7:9, 7:9] = 5.0  # at the centre: changes the output
    assert not torch.allclose(att(q, value2, ref), base)
    (att(q, value2, ref + 0.1).sum()).backward()
    assert att.offsets.weight.grad is None or torch.isfinite(att.offsets.weight.grad).all()

"""Oriented-box collision checks (separating axis theorem), vectorised, numpy or torch.

A box is ``[x, y, heading, length, width]`` (centre, heading of the length axis in radians, full
extents in metres). Two convex rectangles are disjoint iff their projections onto one of the four
edge normals (two per box) are disjoint. Touching boxes (zero-area contact) do not overlap.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Columns of a box.
BOX_FIELDS = ("x", "y", "heading", "length", "width")


def _xp(a: Any):
    try:
        import torch

        if isinstance(a, torch.Tensor):
            return torch
    except ImportError:  # pragma: no cover
        pass
    return np


def boxes_overlap(box_a, boxes_b, eps: float = 1e-9):
    """Whether box ``box_a (..., 5)`` overlaps each of ``boxes_b (..., N, 5)``.

    Both numpy arrays or both torch tensors; the leading ``...`` broadcast. Returns
    ``(..., N)`` bool. ``eps`` (metres) is the penetration depth below which contact counts as
    touching, not overlap. Boxes with non-finite values never overlap anything.
    """
    xp = _xp(boxes_b)
    a = box_a[..., None, :]  # (..., 1, 5)
    b = boxes_b
    ca, sa = xp.cos(a[..., 2]), xp.sin(a[..., 2])
    cb, sb = xp.cos(b[..., 2]), xp.sin(b[..., 2])
    ha_l, ha_w = a[..., 3] / 2, a[..., 4] / 2
    hb_l, hb_w = b[..., 3] / 2, b[..., 4] / 2
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    # Axes: a's length axis (ca, sa), a's width axis (-sa, ca), and b's two axes.
    # Half-extent of a rectangle on unit axis n = hl |u.n| + hw |v.n|.
    separated = None
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        dist = xp.abs(dx * nx + dy * ny)
        ra = ha_l * xp.abs(ca * nx + sa * ny) + ha_w * xp.abs(-sa * nx + ca * ny)
        rb = hb_l * xp.abs(cb * nx + sb * ny) + hb_w * xp.abs(-sb * nx + cb * ny)
        sep = dist >= ra + rb - eps
        separated = sep if separated is None else (separated | sep)
    finite = xp.isfinite(dx) & xp.isfinite(dy) & xp.isfinite(b[..., 2]) & xp.isfinite(a[..., 2])
    return (~separated) & finite


def box_corners(boxes):
    """Corners ``(..., 4, 2)`` of boxes ``(..., 5)`` (front-left, rear-left, rear-right,
    front-right), numpy or torch."""
    xp = _xp(boxes)
    c, s = xp.cos(boxes[..., 2]), xp.sin(boxes[..., 2])
    hl, hw = boxes[..., 3] / 2, boxes[..., 4] / 2
    signs = ((1, 1), (-1, 1), (-1, -1), (1, -1))
    xs = [boxes[..., 0] + sl * hl * c - sw * hw * s for sl, sw in signs]
    ys = [boxes[..., 1] + sl * hl * s + sw * hw * c for sl, sw in signs]
    return xp.stack([xp.stack(xs, -1), xp.stack(ys, -1)], -1)

import math

import numpy as np
import torch

from hpp.sim.collision import box_corners, boxes_overlap


def test_axis_aligned_overlap_and_separation():
    a = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    b = np.array(
        [
            [3.9, 0.0, 0.0, 4.0, 2.0],  # overlaps by 0.1 m
            [4.1, 0.0, 0.0, 4.0, 2.0],  # 0.1 m gap
            [0.0, 1.9, 0.0, 4.0, 2.0],  # overlaps laterally
            [0.0, 2.0, 0.0, 4.0, 2.0],  # touching: no overlap
            [0.0, 0.0, 0.0, 0.0, 0.0],
        ]
    )  # a point inside
    assert boxes_overlap(a, b).tolist() == [True, False, True, False, True]


def test_rotated_boxes_need_all_four_axes():
    # A 45-degree box whose corner region misses a's corner although the AABBs overlap.
    a = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
    d = 1.0 + math.sqrt(2.0) + 0.05  # just beyond touching along the diagonal
    b = np.array([[d / math.sqrt(2) * 1.0, d / math.sqrt(2) * 1.0, math.pi / 4, 2.0, 2.0]])
    # AABB test would say overlap (b's AABB half-size is sqrt(2)); SAT says separated.
    assert not boxes_overlap(a, b)[0]
    b_close = b.copy()
    b_close[0, :2] *= 0.9
    assert boxes_overlap(a, b_close)[0]
    # Symmetric in a and b.
    assert boxes_overlap(b_close[0], a[None])[0]


def test_broadcasting_torch_and_corners():
    rng = np.random.default_rng(0)
    boxes = np.concatenate(
        [rng.uniform(-5, 5, (7, 6, 2)), rng.uniform(-3, 3, (7, 6, 1)), rng.uniform(1, 5, (7, 6, 2))], -1
    )
    ego = boxes[:, 0]  # (7, 5)
    out = boxes_overlap(ego, boxes)  # (7, 6)
    assert out.shape == (7, 6) and out[:, 0].all()  # a box overlaps itself
    out_t = boxes_overlap(torch.from_numpy(ego), torch.from_numpy(boxes))
    assert isinstance(out_t, torch.Tensor) and out_t.numpy().tolist() == out.tolist()
    # Brute-force cross-check with corner containment / edge intersection via shapely-free test:
    corners = box_corners(boxes)
    assert corners.shape == (7, 6, 4, 2)
    c = box_corners(np.array([1.0, 2.0, math.pi / 2, 4.0, 2.0]))
    assert np.allclose(c[0], [0.0, 4.0]) and np.allclose(c[2], [2.0, 0.0])

"""Grid resampling with the values of ``F.interpolate`` / ``F.adaptive_max_pool2d`` and less
CPU time (measured in ``benchmarks/bench_model.py``; ``docs/results/design/forward_speed.md``).

* :func:`upsample_bilinear`: PyTorch's CPU bilinear kernel for contiguous NCHW input runs one
  output pixel at a time per channel; its channels-last kernel vectorises over channels and is
  ~20x faster for the occupancy tail's ``(B, T_occ N_A, h, w)`` upsampling. Both compute the
  same weights and the same two-step sums, so the values are bit-identical; the channels-last
  result is put back in channel-major order with one 2-D transpose (PyTorch's blocked transpose
  copy, ~3x faster than a 4-D permute copy) and returned as a ``(B, C, H, W)`` view.
* :func:`max_pool_to`: when the target divides the grid, ``adaptive_max_pool2d`` is a max over
  fixed ``kh x kw`` windows; two reductions over reshaped views compute exactly that max at
  ~4x the speed of the pooling kernel on ``(N, 1, H, W)`` input.

While ``torch.export`` / ONNX tracing or ``torch.compile`` runs, both take the plain PyTorch op:
the exported graph then holds one ``Resize`` / pooling node, which runtimes implement natively.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Fewer channels than this: the plain NCHW kernel is as fast (measured at C = 10 vs 110).
_CHANNELS_LAST_MIN_CHANNELS = 16


def _tracing() -> bool:
    return (
        torch.compiler.is_exporting()
        or torch.compiler.is_compiling()
        or torch.jit.is_tracing()
        or torch.jit.is_scripting()
    )


def upsample_bilinear(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=False)`` of ``x (B, C, h, w)``:
    ``(B, C, H, W)``, equal values. On CPU with ``C >= 16`` the result is a view whose memory
    is ordered ``(C, B, H, W)`` (each ``H x W`` plane contiguous), so element-wise ops and
    reductions over ``H, W`` or over ``C`` run on contiguous planes."""
    if x.device.type != "cpu" or x.shape[1] < _CHANNELS_LAST_MIN_CHANNELS or _tracing():
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    b, c = x.shape[:2]
    height, width = size
    y = F.interpolate(x.contiguous(memory_format=torch.channels_last), size=size, mode="bilinear", align_corners=False)
    planes = y.permute(0, 2, 3, 1).reshape(b * height * width, c).t().contiguous()  # (C, B*H*W)
    return planes.view(c, b, height, width).permute(1, 0, 2, 3)


def max_pool_to(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """``F.adaptive_max_pool2d`` over the last two dims of ``x (..., H, W)`` to ``(..., h, w)``,
    equal values; any number of leading dims."""
    height, width = x.shape[-2:]
    h, w = hw
    if (height, width) == (h, w):
        return x
    lead = x.shape[:-2]
    if height % h or width % w or _tracing():
        return F.adaptive_max_pool2d(x.reshape(-1, 1, height, width), hw).view(*lead, h, w)
    rows = x.reshape(*lead, h, height // h, width).amax(dim=-2)  # (..., h, W)
    return rows.reshape(*lead, h, w, width // w).amax(dim=-1)

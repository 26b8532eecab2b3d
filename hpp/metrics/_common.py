"""Small helpers shared by the metric modules (tensor conversion, masked means)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from hpp.data.geometry import wrap_angle  # noqa: F401  (re-exported)

ArrayLike = Any  # numpy array, torch tensor or nested sequence


def as_tensor(
    x: ArrayLike, dtype: torch.dtype | None = torch.float64, device: torch.device | None = None
) -> torch.Tensor:
    """numpy / torch / sequence -> torch tensor (no copy when already right)."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        t = torch.as_tensor(np.asarray(x))
    if dtype is not None and t.dtype != dtype:
        t = t.to(dtype)
    if device is not None:
        t = t.to(device)
    return t


def as_bool(x: ArrayLike, device: torch.device | None = None) -> torch.Tensor:
    t = as_tensor(x, dtype=None, device=device)
    return t if t.dtype == torch.bool else t != 0


def to_float(x: torch.Tensor | float) -> float:
    return float(x.item()) if isinstance(x, torch.Tensor) else float(x)


def safe_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """``num / den`` with NaN where ``den == 0`` (no measurement, not a perfect score)."""
    den = den.to(num.dtype) if isinstance(den, torch.Tensor) else torch.tensor(den, dtype=num.dtype)
    return torch.where(den > 0, num / den.clamp_min(1e-30), torch.full_like(num, math.nan))


def divide_no_nan(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """TensorFlow's ``divide_no_nan``: 0 where ``den == 0``."""
    return torch.where(den != 0, num / torch.where(den != 0, den, torch.ones_like(den)), torch.zeros_like(num))


def step_index(seconds: float, dt: float) -> int:
    """Index of the step ``seconds`` after the current one in a future that starts at ``dt``
    (10 Hz: 1 s -> 9, 3 s -> 29, 5 s -> 49)."""
    return int(round(seconds / dt)) - 1

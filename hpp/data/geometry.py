"""Ego-frame geometry and time indexing shared by the feature builders (:mod:`hpp.data.features`,
:mod:`hpp.data.route`) and the simulators.

The ego frame at the current step: origin at the ego's position, +x along its heading, +y to its
left. Time: a scenario logged at another rate than the preset's ``dt`` is subsampled by
``native_stride`` native steps; history step ``k`` (0 … T_h-1) is native step
``current_index - (T_h-1-k) * stride``, future step ``k`` (1 … T_f) is ``current_index + k * stride``
(see :mod:`hpp.data.features`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from hpp.config import DataConfig
from hpp.data.raster import world_to_ego  # the one world→ego transform (re-exported here)
from hpp.data.scenario import HEADING, Scenario

__all__ = [
    "wrap_angle",
    "world_to_ego",
    "ego_to_world",
    "rotate_world_to_ego",
    "rotate_ego_to_world",
    "heading_world_to_ego",
    "heading_ego_to_world",
    "ego_pose_of",
    "native_stride",
    "history_steps_of",
    "future_steps_of",
]


def wrap_angle(angle: np.ndarray | float | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Angles wrapped to one turn around 0 (the one implementation in the package).

    numpy arrays and floats: ``(a + pi) mod 2 pi - pi``, in [-pi, pi); torch tensors:
    ``atan2(sin a, cos a)``, in (-pi, pi], differentiable everywhere (the refinement's costs and
    the metrics use it on tensors)."""
    if isinstance(angle, torch.Tensor):
        return torch.atan2(torch.sin(angle), torch.cos(angle))
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def ego_to_world(points: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`world_to_ego`."""
    points = np.asarray(points, np.float64)
    cos, sin = math.cos(ego_pose[2]), math.sin(ego_pose[2])
    x, y = points[..., 0], points[..., 1]
    return np.stack([cos * x - sin * y + ego_pose[0], sin * x + cos * y + ego_pose[1]], axis=-1)


def rotate_world_to_ego(vectors: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World ``(..., 2)`` direction/velocity vectors → ego frame (rotation only)."""
    vectors = np.asarray(vectors, np.float64)
    cos, sin = math.cos(ego_pose[2]), math.sin(ego_pose[2])
    return np.stack(
        [cos * vectors[..., 0] + sin * vectors[..., 1], -sin * vectors[..., 0] + cos * vectors[..., 1]], axis=-1
    )


def rotate_ego_to_world(vectors: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotate_world_to_ego`."""
    return rotate_world_to_ego(vectors, np.array([0.0, 0.0, -float(ego_pose[2])]))


def heading_world_to_ego(heading: np.ndarray | float, ego_pose: np.ndarray) -> np.ndarray:
    return wrap_angle(np.asarray(heading, np.float64) - ego_pose[2])


def heading_ego_to_world(heading: np.ndarray | float, ego_pose: np.ndarray) -> np.ndarray:
    return wrap_angle(np.asarray(heading, np.float64) + ego_pose[2])


def ego_pose_of(scenario: Scenario, current_index: int, ego_row: int) -> np.ndarray:
    """``(3,)`` float64 world [x, y, heading] of track ``ego_row`` at ``current_index``."""
    state = scenario.states[ego_row, current_index]
    return np.array([state[0], state[1], state[HEADING]], np.float64)


def native_stride(scenario: Scenario, cfg: DataConfig) -> int:
    """Native steps per subsampled step (see the module docstring)."""
    return cfg.native_stride(scenario.dt)


def history_steps_of(current_index: int, stride: int, cfg: DataConfig) -> np.ndarray:
    """``(T_h,)`` native history steps, oldest first; may be negative (→ invalid)."""
    return current_index - (cfg.history_steps - 1 - np.arange(cfg.history_steps)) * stride


def future_steps_of(current_index: int, stride: int, num_steps: int) -> np.ndarray:
    """``(num_steps,)`` native future steps 1 … num_steps after the current one."""
    return current_index + np.arange(1, num_steps + 1) * stride

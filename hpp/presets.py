"""One name per benchmark bundles the data, network and refinement configs.

``get_preset("womd_planning")`` → :class:`Preset` with ``.data`` (:class:`hpp.config.DataConfig`),
``.model`` (:class:`hpp.model.config.ModelConfig`) and ``.refine``
(:class:`hpp.refine.config.RefineConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hpp.config import DATA_PRESETS, DataConfig, get_data_config

PRESET_NAMES = tuple(DATA_PRESETS)


@dataclass(frozen=True)
class Preset:
    name: str
    data: DataConfig
    model: Any
    refine: Any


def get_preset(name: str, ablation: str | None = None, **model_overrides: Any) -> Preset:
    """The preset ``name``; ``ablation`` names a paper ablation row (see :mod:`hpp.model.config`),
    ``model_overrides`` replace :class:`~hpp.model.config.ModelConfig` fields (e.g. ``dropout=0``)."""
    from hpp.model.config import get_model_config

    data = get_data_config(name)
    model = get_model_config(name, data, ablation=ablation, **model_overrides)
    return Preset(name=name, data=data, model=model, refine=refine_config_for(data).for_model(model))


def refine_config_for(data: DataConfig):
    """Refinement per benchmark (paper "Implementation Details"): motion planning (MPC with the
    reference route) on WOMD, path planning without a route on nuScenes and CARLA."""
    from hpp.refine.config import RefineConfig

    problem = "path" if data.name in ("nuscenes", "carla") else "motion"
    return RefineConfig(problem=problem, dt=data.dt)


def build_model(preset: Preset):
    """A freshly initialised HPP network for ``preset``."""
    from hpp.model import HPP

    return HPP(preset.model)

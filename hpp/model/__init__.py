"""The HPP network (paper Sec. III): scene encoder, MS-OccFormer, GTFormer, Ego Planner."""

from hpp.model.config import ABLATIONS, MODEL_PRESETS, NETWORK_SWITCHES, ModelConfig, bev_in_channels, get_model_config
from hpp.model.hpp import HPP, MODEL_INPUTS, HPPExportable
from hpp.model.outputs import HPPOutput

__all__ = [
    "HPP",
    "HPPOutput",
    "HPPExportable",
    "ModelConfig",
    "get_model_config",
    "MODEL_PRESETS",
    "ABLATIONS",
    "NETWORK_SWITCHES",
    "MODEL_INPUTS",
    "bev_in_channels",
]

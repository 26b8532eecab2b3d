"""Scene encoder (paper Sec. III-B): vector part.

Agent histories and map polylines are each encoded by a two-stage PointNet with masked
max-pooling (VectorNet sub-graph): agents over their valid history steps (features of
``AGENT_FEATURES`` plus a one-hot of the step), polylines over their valid points
(``MAP_POINT_FEATURES``), plus embeddings of agent type / map type / traffic-light state /
speed limit. ``Q_s = [Q_Map; Q_A]`` is then encoded jointly by a post-norm transformer
encoder with a key padding mask. Padded agents and polylines are zero in the outputs and are
never keys, so they cannot influence valid outputs. There is no slot embedding, so the
encoder is permutation-equivariant over agents and polylines.

The paper obtains Q_A / Q_Map from DETR-like perception decoders on nuScenes; with WOMD/CARLA's
privileged perception the vectorised inputs take their place (the official WOMD/CARLA code path).
"""

from __future__ import annotations

import torch
from torch import nn

from hpp.data.batch import MAP_TYPES, TRAFFIC_LIGHT_STATES
from hpp.layers import PointNetEncoder, TransformerEncoderLayer
from hpp.model.config import NUM_AGENT_TYPES, ModelConfig

#: Per-feature input scaling of AGENT_FEATURES (positions and velocities in tens of metres).
_AGENT_SCALE = (0.1, 0.1, 1.0, 1.0, 0.1, 0.1, 0.2, 0.5, 0.5, 1.0, 1.0, 1.0, 1.0)
_MAP_SCALE = (0.1, 0.1, 1.0, 1.0)


class SceneEncoder(nn.Module):
    """``forward(inputs) -> (q_agent (B, N_A, D), q_map (B, N_M, D))``."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.history_steps = cfg.history_steps
        self.register_buffer("agent_scale", torch.tensor(_AGENT_SCALE), persistent=False)
        self.register_buffer("map_scale", torch.tensor(_MAP_SCALE), persistent=False)
        self.register_buffer("step_onehot", torch.eye(cfg.history_steps), persistent=False)
        self.agent_encoder = PointNetEncoder(len(_AGENT_SCALE) + cfg.history_steps, d)
        self.agent_type = nn.Embedding(NUM_AGENT_TYPES, d)
        self.map_encoder = PointNetEncoder(len(_MAP_SCALE), d)
        self.map_type = nn.Embedding(len(MAP_TYPES), d)
        self.map_light = nn.Embedding(len(TRAFFIC_LIGHT_STATES), d)
        self.map_speed = nn.Linear(1, d)
        self.layers = nn.ModuleList(
            TransformerEncoderLayer(d, cfg.num_heads, cfg.ffn_dim, cfg.dropout) for _ in range(cfg.encoder_layers)
        )

    def forward(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        hist = inputs["agent_history"]
        b, n, t, _ = hist.shape
        agent_valid = inputs["agent_valid"]
        map_valid = inputs["map_valid"]
        x = torch.cat((hist * self.agent_scale, self.step_onehot.expand(b, n, t, t)), dim=-1)
        hist_valid = inputs["agent_history_valid"] & agent_valid.unsqueeze(-1)
        q_a = self.agent_encoder(x, hist_valid) + self.agent_type(inputs["agent_type"])
        q_a = q_a * agent_valid.unsqueeze(-1).to(q_a.dtype)
        pts_valid = inputs["map_point_valid"] & map_valid.unsqueeze(-1)
        q_m = (
            self.map_encoder(inputs["map_points"] * self.map_scale, pts_valid)
            + self.map_type(inputs["map_type"])
            + self.map_light(inputs["map_traffic_light"])
            + self.map_speed(inputs["map_speed_limit"].unsqueeze(-1) / 30.0)
        )
        q_m = q_m * map_valid.unsqueeze(-1).to(q_m.dtype)
        tokens = torch.cat((q_m, q_a), dim=1)
        valid = torch.cat((map_valid, agent_valid), dim=1)
        for layer in self.layers:
            tokens = layer(tokens, valid)
        tokens = tokens * valid.unsqueeze(-1).to(tokens.dtype)
        nm = q_m.shape[1]
        return tokens[:, nm:], tokens[:, :nm]

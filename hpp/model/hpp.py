"""HPP network (paper Fig. 2): wiring of the scene encoder, GTFormer, MS-OccFormer and the Ego
Planner.

Order of computation (documented choice; the paper's Mode2Occ needs occupancy, which needs
marginal predictions, so level 0 has to come first):

1. Scene encoder: ``Q_A, Q_Map`` (vector part, joint transformer over ``[Q_Map; Q_A]``) and
   ``Q_B`` (BEV backbone: raster Swin encoder, or a plugged-in camera backbone).
2. GTFormer level 0 (independent policies: Mode2Mode, Mode2Agent, Mode2Map) -> ``Y^_0``.
3. MS-OccFormer conditioned on level 0's queries / trajectories / scores (eq. 2) -> ``O^A, O``
   and the attention masks (with the occupancy-flow heads also the occluded occupancy and the
   backward flow; the flow prior reads level 0's positions at each frame's flow origin).
4. ``H_occ = ResConv(max_T Conv(PE(I_B) . O^) + Q_occ)`` (decode grid) from the predicted
   joint occupancy O^ (``ModelConfig.h_occ_source``: the scored one, max-pooled to the grid).
5. GTFormer levels 1..K-1: GT-reasoning on level k-1 and Mode2Occ into ``H_occ``.
6. Ego Planner on level K-1 (GT-reasoning + Mode2Occ + agent/map attention) -> plan.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import nn

from hpp.data.batch import AGENT_POSE, AGENT_SIZE, AGENT_VELOCITY, AGENT_XY
from hpp.data.route import ROUTE_FIELDS
from hpp.layers.resample import max_pool_to
from hpp.model.bev_encoder import BEVBackbone, RasterBEVEncoder
from hpp.model.config import NUM_AGENT_TYPES, ModelConfig
from hpp.model.ego_planner import EgoPlanner
from hpp.model.gtformer import GTFormer, OccupancyFusion
from hpp.model.ms_occformer import MSOccFormer
from hpp.model.outputs import HPPOutput, OccFormerOutput, SceneContext
from hpp.model.scene_encoder import SceneEncoder

#: ``HPPBatch`` fields the network reads (in this order for :class:`HPPExportable`).
MODEL_INPUTS = (
    "agent_history",
    "agent_history_valid",
    "agent_valid",
    "agent_type",
    "map_points",
    "map_point_valid",
    "map_valid",
    "map_type",
    "map_traffic_light",
    "map_speed_limit",
    *ROUTE_FIELDS,
    "bev_raster",
)


class HPP(nn.Module):
    """The HPP network. ``forward(batch: HPPBatch | dict[str, Tensor]) -> HPPOutput``."""

    def __init__(self, cfg: ModelConfig, bev_backbone: BEVBackbone | None = None):
        super().__init__()
        self.cfg = cfg
        self.scene_encoder = SceneEncoder(cfg)
        self.bev_encoder = RasterBEVEncoder(cfg) if bev_backbone is None else bev_backbone
        self.gtformer = GTFormer(cfg)
        self.occformer = MSOccFormer(cfg)
        self.occ_fusion = OccupancyFusion(cfg)
        self.planner = EgoPlanner(cfg)
        table = torch.zeros(NUM_AGENT_TYPES, dtype=torch.bool)
        table[list(cfg.occ_agent_types)] = True
        self.register_buffer("occ_type_table", table, persistent=False)
        self.register_buffer("occ_index", torch.tensor([f - 1 for f in cfg.occupancy_frames]), persistent=False)
        # Each frame's flow origin as an index into [current position, future steps...].
        self.register_buffer(
            "flow_origin_index",
            torch.tensor([max(0, f - cfg.flow_interval) for f in cfg.occupancy_frames]),
            persistent=False,
        )

    # Anchors are part of GTFormer's state dict; this is a convenience.
    def set_anchors_from_endpoints(self, endpoints, types, seed: int = 0) -> None:
        self.gtformer.set_anchors_from_endpoints(endpoints, types, seed)

    def h_occ_probability(self, occ: OccFormerOutput) -> torch.Tensor:
        """``(B, T_occ, h, w)`` occupancy probabilities H_occ is built from (see
        ``ModelConfig.h_occ_source``)."""
        if self.cfg.h_occ_source == "decode":
            return torch.sigmoid(occ.joint_logits_decode)
        # Pooled before the sigmoid: a monotone function commutes with the max (same values)
        # and runs on 1/16 of the cells.
        return torch.sigmoid(max_pool_to(occ.joint_logits, tuple(self.cfg.decode_hw)))  # (B, T, h, w)

    def forward(self, batch: Any) -> HPPOutput:
        if isinstance(batch, dict):
            inputs = batch
        else:
            inputs = {name: getattr(batch, name) for name in MODEL_INPUTS}
        return self.run(inputs)

    def run(self, inputs: dict[str, torch.Tensor]) -> HPPOutput:
        """The network on ``inputs`` (:data:`MODEL_INPUTS` by name, as the batch's fields; the
        plug-in BEV backbone may read more)."""
        cfg = self.cfg
        agent_valid = inputs["agent_valid"]
        q_agent, q_map = self.scene_encoder(inputs)
        q_b = self.bev_encoder(inputs)
        ctx = SceneContext(q_agent=q_agent, agent_valid=agent_valid, q_map=q_map, map_valid=inputs["map_valid"])
        last = inputs["agent_history"][:, :, -1]
        pose = last[..., AGENT_POSE]
        # Constant-velocity extrapolation (B, N, T, 2): the base the trajectory and plan decoders
        # add their offsets to (see GMMDecoder).
        horizon = torch.arange(1, cfg.future_steps + 1, device=last.device, dtype=last.dtype) * cfg.dt
        base = last[..., None, AGENT_XY] + last[..., None, AGENT_VELOCITY] * horizon[:, None]
        gt = self.gtformer
        intention = gt.intention_points(inputs["agent_type"], pose)
        levels = [gt.level(0, gt.init_queries(q_agent, intention), ctx, base)]

        joint_valid = agent_valid & self.occ_type_table[inputs["agent_type"]]
        if not cfg.occ_include_ego:
            joint_valid = torch.cat((torch.zeros_like(joint_valid[:, :1]), joint_valid[:, 1:]), dim=1)
        first = levels[0]
        traj_origin = None
        if cfg.occ_flow_head and cfg.occ_flow_prior:
            now = last[..., None, None, AGENT_XY].expand(-1, -1, first.traj.shape[2], 1, -1)
            traj_origin = torch.cat((now, first.traj), dim=3).index_select(3, self.flow_origin_index)
        occ = self.occformer(
            q_b,
            q_agent,
            agent_valid,
            joint_valid,
            first.query,
            first.traj.index_select(3, self.occ_index),
            first.scores,
            last[..., AGENT_SIZE],
            traj_origin,
        )
        ctx = replace(ctx, h_occ=self.occ_fusion(self.h_occ_probability(occ), self.occformer.grid_pe, occ.q_occ))
        for k in range(1, cfg.num_levels):
            levels.append(gt.level(k, levels[-1].query, ctx, base, levels[-1]))
        plan = self.planner(inputs, ctx, levels[-1], base[:, 0, : cfg.plan_steps])
        return HPPOutput(
            trajectories=torch.stack([lv.traj for lv in levels]),
            log_sigma=torch.stack([lv.log_sigma for lv in levels]),
            scores=torch.stack([lv.scores for lv in levels]),
            occ_agent_logits=occ.agent_logits,
            occ_joint_logits=occ.joint_logits,
            attention_mask_logits=occ.mask_logits,
            plan=plan,
            occ_agent_logits_decode=occ.agent_logits_decode,
            occ_joint_logits_decode=occ.joint_logits_decode,
            mask_head_logits=occ.mask_head_logits,
            occ_occluded_logits=occ.occluded_logits,
            occ_flow=occ.flow,
        )


class HPPExportable(nn.Module):
    """Inference path with tensor-only inputs/outputs (for ``torch.export`` / deployment):
    ``forward(*tensors in MODEL_INPUTS order) -> (trajectories[-1] (B, N, M, T, 2),
    scores[-1] (B, N, M), occ_joint_logits (B, T_occ, H, W), plan (B, T_p, 3))``."""

    def __init__(self, model: HPP):
        super().__init__()
        self.model = model

    def forward(self, *tensors: torch.Tensor):
        out = self.model.run(dict(zip(MODEL_INPUTS, tensors)))
        return out.trajectories[-1], out.scores[-1], out.occ_joint_logits, out.plan

"""Ego Planner (paper Sec. III-E, Fig. 4c): hybrid-prediction-aware plan query.

* Plan context ``H_E = G + TL (+ s_ego)``: ``G`` = MLP(PE(goal)) + a PointNet over the
  reference route (x, y, heading, curvature, s, speed limit); ``TL`` = embedding of the ego
  lane's signal state + MLP of the first red-light stop line on the route (arc length, valid);
  ``s_ego`` = MLP(ego status) when ``planner_ego_status`` (the paper's optional HPP‡ input, off
  by default; ``ModelConfig.ego_status_features`` says which quantities, {v, psi} as the paper).
* ``Q_E = max_M MLP([Q^0_{M,K-1}; H_E])`` from the ego's (slot 0) last-level mode queries.
* ``L_p`` layers of the GTFormer layer design without Mode2Mode (a single query):
  GT-reasoning over the other agents' last-level policies fused by eq. 2 (``planner_motion``),
  Mode2Agent, Mode2Map and Mode2Occ into H_occ around the ego's most likely last-level
  trajectory (``planner_occ``).
* Decoder: MLP -> ``(T_p, 3)`` [x, y, heading] in the ego frame.

``planner_imitation`` (Table 6's Vanilla IL, default off): a plain imitation planner,
``Q_E = MLP([Q_A[ego]; H_E])`` from the scene encoder's ego token instead of GTFormer's
last-level ego mode queries, no planner layers (no interaction or occupancy attention), the same
decoder. Off, the module is built and runs exactly as before (same parameters, same order).
"""

from __future__ import annotations

import torch
from torch import nn

from hpp.data.batch import EGO_STATUS_FEATURES, TRAFFIC_LIGHT_STATES
from hpp.layers import MLP, PointNetEncoder, sine_embed_2d
from hpp.model.config import ModelConfig
from hpp.model.fusion import MarginalFusion, to_grid_coords
from hpp.model.gtformer import GTLayer, shrink_last_layer
from hpp.model.outputs import LevelOutput, SceneContext

_ROUTE_SCALE = (0.1, 0.1, 1.0, 10.0, 0.02, 1.0 / 30.0)


class EgoPlanner(nn.Module):
    """``forward(inputs, ctx, policy, base) -> plan (B, T_p, 3)`` with GTFormer's last level
    ``policy`` (:class:`~hpp.model.outputs.LevelOutput`: its ``query``, ``traj`` and ``scores``)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.register_buffer("route_scale", torch.tensor(_ROUTE_SCALE), persistent=False)
        self.register_buffer("occ_index", torch.tensor([f - 1 for f in cfg.occupancy_frames]), persistent=False)
        self.goal = MLP(d, d, d)
        self.route = PointNetEncoder(len(_ROUTE_SCALE), d)
        self.light = nn.Embedding(len(TRAFFIC_LIGHT_STATES), d)
        self.stop = MLP(2, d, d)
        if cfg.planner_ego_status:
            self.status = MLP(len(cfg.ego_status_features), d, d)
            columns = [EGO_STATUS_FEATURES.index(f) if f != "heading" else -1 for f in cfg.ego_status_features]
            self.register_buffer("status_columns", torch.tensor(columns), persistent=False)
        self.query = MLP(2 * d, d, d)
        # Vanilla IL has no planner layers: nothing is built that it would not train.
        layers = 0 if cfg.planner_imitation else cfg.planner_layers
        if cfg.planner_motion and not cfg.planner_imitation:
            self.gt_fusion = MarginalFusion(cfg, cfg.num_occ_frames, per_step=False, score_scaling=cfg.gt_score_scaling)
        self.layers = nn.ModuleList(
            GTLayer(cfg, mode2mode=False, gt=cfg.planner_motion, occ=cfg.planner_occ) for _ in range(layers)
        )
        # The decoder is linear and also sees the plan context H_E directly (a skip past the L_p
        # layers): our choice. With a ReLU hidden layer here, training on every-agent-ego samples
        # drove all hidden units dead within ~100 steps and the plan froze at its base.
        self.decoder = MLP(2 * d, d, cfg.plan_steps * 3, num_layers=1)
        shrink_last_layer(self.decoder)

    def context(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """``H_E (B, D)``."""
        d = self.cfg.d_model
        route = torch.cat((inputs["route"], inputs["route_speed_limit"].unsqueeze(-1)), dim=-1)
        h = self.goal(sine_embed_2d(inputs["goal"], d, self.cfg.pe_range_m))
        h = h + self.route(route * self.route_scale, inputs["route_valid"])
        sv = inputs["route_stop_valid"].to(route.dtype)
        h = (
            h
            + self.light(inputs["ego_traffic_light"])
            + self.stop(torch.stack((inputs["route_stop_s"] * sv * 0.02, sv), dim=-1))
        )
        if self.cfg.planner_ego_status:
            h = h + self.status(self.status_features(inputs["ego_status"]) * 0.1)
        return h

    def status_features(self, ego_status: torch.Tensor) -> torch.Tensor:
        """``(B, len(ego_status_features))`` from ``ego_status (B, 5)``: the named columns, and
        ``heading`` = direction of the ego-frame velocity (0 below 0.5 m/s)."""
        vx, vy, speed = ego_status[:, 0], ego_status[:, 1], ego_status[:, 2]
        heading = torch.where(speed > 0.5, torch.atan2(vy, vx), torch.zeros_like(speed))
        extended = torch.cat((ego_status, heading[:, None]), dim=-1)  # column -1 = heading
        return extended[:, self.status_columns]

    def forward(
        self, inputs: dict[str, torch.Tensor], ctx: SceneContext, policy: LevelOutput, base: torch.Tensor
    ) -> torch.Tensor:
        """``base (B, T_p, 2)``: the ego's constant-velocity extrapolation; the decoder outputs
        offsets from it (and the heading directly), like the GTFormer decoders."""
        if self.cfg.planner_imitation:
            return self.imitation_plan(inputs, ctx, base)
        query, traj, scores = policy.query, policy.traj, policy.scores
        b, n, m, d = query.shape
        h_e = self.context(inputs)
        q_e = self.query(torch.cat((query[:, 0], h_e[:, None].expand(b, m, d)), dim=-1)).amax(dim=1)
        q_e = q_e.view(b, 1, 1, d)
        gt_tokens = gt_mask = ref = None
        if self.cfg.planner_motion:
            traj_sel = traj.index_select(3, self.occ_index)
            gt_tokens = self.gt_fusion(query, traj_sel, scores, ctx.q_agent)
            not_ego = torch.ones(n, dtype=torch.bool, device=query.device)
            not_ego[0] = False
            gt_mask = (ctx.agent_valid & not_ego)[:, None, :]
        if self.cfg.planner_occ:
            best = scores[:, 0].argmax(dim=-1)  # (B,)
            ego_traj = traj[:, 0].detach()[torch.arange(b, device=traj.device), best]  # (B, T, 2)
            ref = to_grid_coords(ego_traj.index_select(1, self.occ_index), self.cfg).view(b, 1, 1, -1, 2)
        for layer in self.layers:
            q_e = layer(q_e, ctx, gt_tokens, gt_mask, ref)
        plan = self.decoder(torch.cat((q_e.view(b, d), h_e), dim=-1)).view(b, self.cfg.plan_steps, 3)
        return torch.cat((plan[..., :2] * self.cfg.offset_scale_m + base, plan[..., 2:]), dim=-1)

    def imitation_plan(self, inputs: dict[str, torch.Tensor], ctx: SceneContext, base: torch.Tensor) -> torch.Tensor:
        """Vanilla IL (``planner_imitation``): ``plan (B, T_p, 3)`` from the scene encoder's ego
        token ``ctx.q_agent[:, 0] (B, D)`` and ``H_E (B, D)`` alone; GTFormer's queries,
        trajectories and scores and the occupancy features are not read."""
        b = ctx.q_agent.shape[0]
        h_e = self.context(inputs)
        q_e = self.query(torch.cat((ctx.q_agent[:, 0], h_e), dim=-1))  # (B, D)
        plan = self.decoder(torch.cat((q_e, h_e), dim=-1)).view(b, self.cfg.plan_steps, 3)
        return torch.cat((plan[..., :2] * self.cfg.offset_scale_m + base, plan[..., 2:]), dim=-1)

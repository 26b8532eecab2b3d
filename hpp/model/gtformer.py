"""GTFormer (paper Sec. III-D, Fig. 4a/b): level-k game-theoretic reasoning over all agents.

* Motion queries ``Q^A_M = MLP([PE(I_A); Q_A])`` from M intention anchors per agent: the
  anchors (buffer ``anchors (NUM_AGENT_TYPES, M, 2)``, saved with the model) are endpoints in
  each agent's own frame (x along its current heading), picked by its type, rotated/translated
  into the ego frame. :meth:`GTFormer.set_anchors_from_endpoints` fits them by k-means of
  training endpoints per type; before fitting they are a fan (see :func:`default_anchors`).
* K levels with the same layer design and separate weights (as GameFormer): **Mode2Mode**
  self-attention over an agent's modes; **GT-reasoning** cross-attention to the other agents'
  level-(k-1) policies fused by eq. 2 (one token per agent), with a mask hiding the agent's
  own policy (omitted at k=0); **Mode2Agent**; **Mode2Map**; **Mode2Occ** deformable
  cross-attention into H_occ with N_p offsets around each of the agent's level-(k-1) mode
  trajectory points at the occupancy frames (projected by P, detached, as Deformable DETR's
  iterative references); omitted at k=0 because H_occ needs MS-OccFormer, which needs the
  level-0 policies. ``Q_{M,k} = FFN([F_GT + F_A; F_Map; F_occ])`` is a linear fusion of the
  concatenation, residual + LayerNorm, then a residual FFN.
* A GMM decoder per level: means (offsets from the agent's current position, ego frame),
  log sigma ``(T, 2)`` and mode score logits.
* :class:`OccupancyFusion`: ``H_occ = ResConv(max_T Conv(PE(I_B) . O^) + Q_occ)`` (Fig. 4b).
  ``Conv`` is 1x1, so ``Conv(PE . O_t) = O_t (W PE) + b`` is computed that way (identical, and
  T times cheaper).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hpp.layers import FFN, MLP, AttentionBlock, DeformableCrossAttention, MultiHeadAttention, sine_embed_2d
from hpp.model.config import NUM_AGENT_TYPES, ModelConfig
from hpp.model.fusion import MarginalFusion, to_grid_coords
from hpp.model.outputs import LevelOutput, SceneContext

#: Typical speed (m/s) per agent type used for the default anchor fan:
#: UNSET, VEHICLE, PEDESTRIAN, CYCLIST, OTHER.
DEFAULT_ANCHOR_SPEED = (6.0, 8.0, 1.4, 5.0, 3.0)


def default_anchors(num_modes: int, horizon_s: float) -> torch.Tensor:
    """Default intention anchors ``(NUM_AGENT_TYPES, M, 2)`` in the agent frame: mode 0 is a
    near-stop (20 % of the typical travel distance, straight), modes 1..M-1 a fan of endpoints at
    the typical travel distance ``speed * horizon`` over headings in [-0.6, 0.6] rad (about
    +-35 deg), speeds :data:`DEFAULT_ANCHOR_SPEED`."""
    out = torch.zeros(NUM_AGENT_TYPES, num_modes, 2)
    for t, v in enumerate(DEFAULT_ANCHOR_SPEED):
        r = v * horizon_s
        out[t, 0] = torch.tensor([0.2 * r, 0.0])
        if num_modes > 1:
            ang = torch.linspace(-0.6, 0.6, num_modes - 1) if num_modes > 2 else torch.zeros(1)
            out[t, 1:, 0] = r * ang.cos()
            out[t, 1:, 1] = r * ang.sin()
    return out


def gt_key_mask(agent_valid: torch.Tensor, num_modes: int) -> torch.Tensor:
    """``(B, N*M, N)`` GT-reasoning mask: query (agent i, mode m) sees valid agents j != i."""
    b, n = agent_valid.shape
    eye = torch.eye(n, dtype=torch.bool, device=agent_valid.device)
    m = agent_valid[:, None, :] & ~eye[None]  # (B, N, N)
    return m[:, :, None, :].expand(b, n, num_modes, n).reshape(b, n * num_modes, n)


class GTLayer(nn.Module):
    """One reasoning layer (Fig. 4a); the Ego Planner reuses it without Mode2Mode.

    ``forward(q (B, Nq, Mq, D), ctx: SceneContext, gt_tokens (B, N, D) | None,
    gt_mask (B, Nq*Mq, N) | None, ref (B, Nq, Mq, R, 2) | None)``; a layer with Mode2Occ needs
    ``ctx.h_occ``.
    """

    def __init__(self, cfg: ModelConfig, mode2mode: bool, gt: bool, occ: bool):
        super().__init__()
        d, nh, p = cfg.d_model, cfg.num_heads, cfg.dropout
        self.has_mode2mode, self.has_gt, self.has_occ = mode2mode, gt, occ
        if mode2mode:
            self.mode2mode = AttentionBlock(d, nh, dropout=p)
        if gt:
            self.gt_attn = MultiHeadAttention(d, nh, dropout=p)
        self.agent_attn = MultiHeadAttention(d, nh, dropout=p)
        self.map_attn = MultiHeadAttention(d, nh, dropout=p)
        if occ:
            self.occ_attn = DeformableCrossAttention(d, d, nh, cfg.num_occ_frames, cfg.mode2occ_points)
        self.fuse = nn.Linear((3 if occ else 2) * d, d)
        self.drop = nn.Dropout(p)
        self.norm = nn.LayerNorm(d)
        self.ffn = FFN(d, cfg.ffn_dim, p)

    def forward(self, q: torch.Tensor, ctx: SceneContext, gt_tokens=None, gt_mask=None, ref=None) -> torch.Tensor:
        b, n, m, d = q.shape
        if self.has_mode2mode:
            x = self.mode2mode(q.reshape(b * n, m, d), q.reshape(b * n, m, d)).reshape(b, n * m, d)
        else:
            x = q.reshape(b, n * m, d)
        f_a = self.agent_attn(x, ctx.q_agent, mask=ctx.agent_valid[:, None, :])
        if self.has_gt:
            f_a = f_a + self.gt_attn(x, gt_tokens, mask=gt_mask)
        parts = [f_a, self.map_attn(x, ctx.q_map, mask=ctx.map_valid[:, None, :])]
        if self.has_occ:
            parts.append(self.occ_attn(x, ctx.h_occ, ref.reshape(b, n * m, ref.shape[-2], 2)))
        x = self.norm(x + self.drop(self.fuse(torch.cat(parts, dim=-1))))
        return self.ffn(x).view(b, n, m, d)


def shrink_last_layer(mlp: nn.Module, factor: float = 0.01) -> None:
    """Scale the last linear layer of an MLP down so that a fresh decoder starts (almost) at its
    base trajectory; not zero, so every layer still gets a gradient on the first step."""
    last = [m for m in mlp.modules() if isinstance(m, nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(factor)
        last.bias.mul_(factor)


class GMMDecoder(nn.Module):
    """Per-mode GMM head: ``(B, N, M, D)`` -> means ``(B, N, M, T, 2)``, log sigma
    ``(B, N, M, T, 2)``, score logits ``(B, N, M)``.

    The means are decoded as offsets from each agent's constant-velocity extrapolation
    ``base (B, N, T, 2)`` (our choice, not the paper's: the GMM form is unchanged, but a freshly
    initialised decoder starts at the constant-velocity forecast and learns the residual, which
    trains far faster on small data)."""

    def __init__(self, d: int, steps: int, offset_scale: float = 1.0):
        super().__init__()
        self.steps = steps
        self.offset_scale = offset_scale
        self.traj = MLP(d, d, steps * 4)
        self.score = MLP(d, d, 1)
        shrink_last_layer(self.traj)

    def forward(self, q: torch.Tensor, base: torch.Tensor):
        b, n, m, _ = q.shape
        out = self.traj(q).view(b, n, m, self.steps, 4)
        mean = out[..., :2] * self.offset_scale + base[:, :, None]
        return mean, out[..., 2:], self.score(q).squeeze(-1)


class OccupancyFusion(nn.Module):
    """``H_occ = ResConv(max_T Conv(PE(I_B) . O^) + Q_occ)`` -> ``(B, D, h, w)``.

    ``forward(occ_prob (B, T, h, w), grid_pe (h, w, D), q_occ (B, h, w, D))``.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.proj = nn.Linear(d, d)
        self.conv1 = nn.Conv2d(d, d, 3, padding=1)
        self.conv2 = nn.Conv2d(d, d, 3, padding=1)

    def forward(self, occ_prob: torch.Tensor, grid_pe: torch.Tensor, q_occ: torch.Tensor) -> torch.Tensor:
        c = F.linear(grid_pe, self.proj.weight)  # (h, w, D)
        # max_t (O_t c) = c max_t O_t where c >= 0 and c min_t O_t where c < 0 (exactly, as
        # rounding is monotonic), without the (B, T, h, w, D) product.
        peak = torch.where(c >= 0, occ_prob.amax(dim=1).unsqueeze(-1) * c, occ_prob.amin(dim=1).unsqueeze(-1) * c)
        x = peak + self.proj.bias + q_occ  # (B, h, w, D)
        x = x.permute(0, 3, 1, 2)
        return F.relu(x + self.conv2(F.relu(self.conv1(x))))


class GTFormer(nn.Module):
    """Motion-query initialisation and the K reasoning levels (run level by level by
    :class:`hpp.model.HPP`, which interleaves MS-OccFormer after level 0)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.num_modes = cfg.num_modes
        self.register_buffer("anchors", default_anchors(cfg.num_modes, cfg.future_steps * cfg.dt))
        self.register_buffer("occ_index", torch.tensor([f - 1 for f in cfg.occupancy_frames]), persistent=False)
        self.query_mlp = MLP(2 * d, d, d)
        self.layers = nn.ModuleList(
            GTLayer(cfg, mode2mode=True, gt=(k > 0 and cfg.gt_reasoning), occ=(k > 0 and cfg.gt_mode2occ))
            for k in range(cfg.num_levels)
        )
        self.decoders = nn.ModuleList(
            GMMDecoder(d, cfg.future_steps, cfg.offset_scale_m) for _ in range(cfg.num_levels)
        )
        if cfg.gt_reasoning:
            self.gt_fusion = nn.ModuleList(
                MarginalFusion(cfg, cfg.num_occ_frames, per_step=False, score_scaling=cfg.gt_score_scaling)
                for _ in range(cfg.num_levels - 1)
            )

    @torch.no_grad()
    def set_anchors_from_endpoints(self, endpoints, types, seed: int = 0) -> None:
        """Fit the anchors by k-means (``scipy.cluster.vq.kmeans2``, k-means++ init, fixed seed)
        of training endpoints ``(N, 2)`` in the agents' own frames, per type ``(N,)``. Types with
        fewer than M endpoints keep their current anchors. Clusters are ordered by angle."""
        from scipy.cluster.vq import kmeans2

        endpoints = np.asarray(endpoints, dtype=np.float64).reshape(-1, 2)
        types = np.asarray(types).reshape(-1)
        for t in range(NUM_AGENT_TYPES):
            pts = endpoints[types == t]
            if len(pts) < self.num_modes:
                continue
            centres, _ = kmeans2(pts, self.num_modes, minit="++", seed=seed)
            order = np.lexsort((np.hypot(centres[:, 0], centres[:, 1]), np.arctan2(centres[:, 1], centres[:, 0])))
            self.anchors[t] = torch.as_tensor(centres[order], dtype=self.anchors.dtype)

    def intention_points(self, agent_type: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """I_A ``(B, N, M, 2)`` in the ego frame; ``pose (B, N, 4)`` = [x, y, cos, sin]."""
        a = self.anchors[agent_type]  # (B, N, M, 2)
        c, s = pose[..., 2:3], pose[..., 3:4]
        x = c * a[..., 0] - s * a[..., 1] + pose[..., 0:1]
        y = s * a[..., 0] + c * a[..., 1] + pose[..., 1:2]
        return torch.stack((x, y), dim=-1)

    def init_queries(self, q_agent: torch.Tensor, intention: torch.Tensor) -> torch.Tensor:
        """``Q^A_M = MLP([PE(I_A); Q_A])`` -> ``(B, N, M, D)``."""
        d = q_agent.shape[-1]
        pe = sine_embed_2d(intention, d, self.cfg.pe_range_m)
        return self.query_mlp(torch.cat((pe, q_agent.unsqueeze(2).expand_as(pe)), dim=-1))

    def occ_refs(self, traj: torch.Tensor) -> torch.Tensor:
        """Mode2Occ references: ``traj (B, N, M, T, 2)`` at the occupancy frames, projected to
        grid coordinates and detached: ``(B, N, M, T_occ, 2)``."""
        return to_grid_coords(traj.detach().index_select(3, self.occ_index), self.cfg)

    def level(
        self, k: int, q: torch.Tensor, ctx: SceneContext, base: torch.Tensor, prev: LevelOutput | None = None
    ) -> LevelOutput:
        """Run reasoning level ``k`` on queries ``q (B, N, M, D)`` (level k-1's queries, or the
        initial ones at k = 0); ``prev``: level k-1's output (``None`` at k = 0)."""
        layer = self.layers[k]
        gt_tokens = gt_mask = ref = None
        if layer.has_gt:
            traj_sel = prev.traj.index_select(3, self.occ_index)
            gt_tokens = self.gt_fusion[k - 1](prev.query, traj_sel, prev.scores, ctx.q_agent)
            gt_mask = gt_key_mask(ctx.agent_valid, q.shape[2])
        if layer.has_occ:
            ref = self.occ_refs(prev.traj)
        q = layer(q, ctx, gt_tokens, gt_mask, ref)
        traj, log_sigma, scores = self.decoders[k](q, base)
        return LevelOutput(query=q, traj=traj, log_sigma=log_sigma, scores=scores)

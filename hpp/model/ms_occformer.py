"""MS-OccFormer (paper Sec. III-C, Fig. 3): multi-scale marginal-conditioned occupancy.

Reading of the paper (and the choices where it is ambiguous, following the official code's
structure):

* ``Q_occ = MLP([PE(I_B); Q_B])`` at the decode grid ``h x w = H/bev_stride`` (1/4), I_B the
  ego-frame centres of the grid cells. ``Q^{l,0}_occ`` for the L scales is Q_occ
  adaptive-average-pooled to ``h/2^(L-1-l)`` and projected to ``occ_dims[l]`` channels
  (l = 0 coarsest ... L-1 finest = the decode grid, kept narrow).
* Marginal features ``H_traj (B, T_occ, N_A, D)`` by eq. 2 (:class:`MarginalFusion`, per
  horizon step) from GTFormer's level-0 queries, trajectories (at the occupancy frames) and
  scores.
* Streaming over the T_occ frames (a Python loop over frames and scales only; agents, modes and
  cells are batched). At frame t, with the previous frame's states ``Q^{l,t-1}``:
    - learnable mask at the coarsest scale ``M^0 = M^^0 = sigma(Q^0 . MLP_0(H^t)^T)``;
    - **global** stage: a vanilla transformer decoder layer (self-attention over the coarse
      cells, cross-attention to H^t under the mask, FFN) -> ``Q^{0,t}``;
    - for each finer scale l: upscaling ``Q^l <- LN(Q^{l,t-1} + Linear(Up(Q^{l-1,t})))``, mask
      ``M^l = lambda Up(M^{l-1}) + (1-lambda) sigma(Q^l . MLP_l(H^t)^T)``, then the **local**
      stage, a SW-MCA block (:class:`hpp.layers.SWMCABlock`; windows shifted on odd frames)
      under the mask -> ``Q^{l,t}``;
    - eq. 3 ``O^A_t = Q^{L,t} . MLP(H^t)^T`` (logits), ``O_t = max_A O^A_t`` over the agents
      that count.
  Masks enter attention as ``M > mask_threshold`` (0.3), restricted to valid agents; a cell
  with no agent above the threshold attends to all valid agents (the official code's rule). The
  masks are computed from the queries *before* each stage (Mask2Former order); their logits
  ``logit(M^l)`` are returned for supervision.
* Logits are decoded at the decode grid and bilinearly upsampled to ``H x W``; the full-res
  joint logits are the max over agents of the upsampled per-agent logits.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hpp.layers import MLP, SWMCABlock, TransformerDecoderLayer, sine_embed_2d
from hpp.model.config import ModelConfig
from hpp.model.fusion import MarginalFusion, grid_cell_positions

#: Logit used where no agent counts in the joint occupancy.
EMPTY_LOGIT = -1.0e4


def _resize(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a channels-last ``(B, h, w, C)`` grid."""
    if tuple(x.shape[1:3]) == tuple(hw):
        return x
    y = F.interpolate(x.permute(0, 3, 1, 2), size=hw, mode="bilinear", align_corners=False)
    return y.permute(0, 2, 3, 1)


def _heads(dim: int, max_heads: int) -> int:
    h = max(1, min(max_heads, dim // 16))
    while dim % h:
        h -= 1
    return h


class MSOccFormer(nn.Module):
    """``forward(q_b, q_agent, agent_valid, joint_valid, q_modes, traj_occ, scores, agent_size) -> dict``.

    Inputs: ``q_b (B, h, w, D)``; ``q_agent (B, N, D)``; ``agent_valid (B, N)``;
    ``joint_valid (B, N)`` agents that count in the joint occupancy; ``q_modes (B, N, M, D)``,
    ``traj_occ (B, N, M, T_occ, 2)`` and ``scores (B, N, M)`` of GTFormer level 0;
    ``agent_size (B, N, 2)`` [length, width] (for the trajectory prior).
    Returns ``q_occ (B, h, w, D)``, ``agent_logits_decode (B, T_occ, h, w, N)`` (or None),
    ``joint_logits_decode (B, T_occ, h, w)``, ``agent_logits``/``joint_logits`` at ``H x W``
    and ``mask_logits`` (list per scale, coarsest first, ``(B, T_occ, h_l, w_l, N)``).
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        L = cfg.occ_scales
        dims = cfg.occ_dims
        self.hw = [cfg.scale_hw(l) for l in range(L)]
        self.lam = cfg.mask_lambda
        self.thr = cfg.mask_threshold
        pos = grid_cell_positions(cfg, cfg.decode_hw)
        self.register_buffer("grid_pe", sine_embed_2d(pos, d, cfg.pe_range_m), persistent=False)
        self.query_mlp = MLP(2 * d, d, d)
        self.scale_proj = nn.ModuleList(nn.Linear(d, dims[l]) for l in range(L))
        self.up_proj = nn.ModuleList(nn.Linear(dims[l - 1], dims[l]) for l in range(1, L))
        self.up_norm = nn.ModuleList(nn.LayerNorm(dims[l]) for l in range(1, L))
        self.fusion = MarginalFusion(cfg, cfg.num_occ_frames, per_step=True,
                                     score_scaling=cfg.occ_score_scaling,
                                     motion_fusion=cfg.occ_motion_fusion)
        if cfg.occ_attention_mask:
            self.mask_mlps = nn.ModuleList(MLP(d, d, dims[l]) for l in range(L))
        if cfg.occ_global_integration:
            self.global_layer = TransformerDecoderLayer(dims[0], _heads(dims[0], cfg.num_heads),
                                                        dims[0] * cfg.occ_ffn_ratio, kdim=d,
                                                        dropout=cfg.dropout)
        if cfg.occ_local_integration:
            self.local_layers = nn.ModuleList(
                SWMCABlock(dims[l], d, _heads(dims[l], cfg.num_heads), dims[l] * cfg.occ_ffn_ratio,
                           self.hw[l], cfg.window, cfg.dropout) for l in range(1, L))
        if cfg.occ_agent_conditioned:
            self.occ_mlp = MLP(d, d, dims[-1])
        else:
            self.joint_head = nn.Linear(dims[-1], 1)
        if cfg.occ_trajectory_prior:
            self.register_buffer("cell_xy", grid_cell_positions(cfg, (cfg.grid_height, cfg.grid_width)),
                                 persistent=False)
            self.prior_weight = nn.Parameter(torch.ones(()))
            self.prior_bias = nn.Parameter(torch.zeros(()))

    def trajectory_prior(self, traj_occ: torch.Tensor, scores: torch.Tensor, agent_size: torch.Tensor) -> torch.Tensor:
        """``log(eps + sum_m p_m exp(-|c - y_m,t|^2 / (2 s^2)))`` per cell ``c`` of the full grid:
        ``(B, T_occ, H, W, N)``; ``s`` = half the geometric mean of the agent's length and width
        (at least 0.5 m), so the bump covers about the agent's box. Trajectories and scores are
        detached: the prior conditions the occupancy, it does not train the trajectories."""
        prob = scores.detach().softmax(-1).log()                                   # (B, N, M)
        spread = (0.5 * (agent_size[..., 0] * agent_size[..., 1]).clamp(min=0).sqrt()).clamp(min=0.5)
        delta = self.cell_xy[None, None, None, None] - traj_occ.detach()[..., None, None, :]
        log_bump = -delta.pow(2).sum(-1) / (2 * spread[:, :, None, None, None, None] ** 2)  # (B, N, M, T, H, W)
        mixture = torch.logsumexp(log_bump + prob[..., None, None, None], dim=2)          # (B, N, T, H, W)
        mixture = torch.logaddexp(mixture, torch.full((), math.log(1e-4), dtype=mixture.dtype,
                                                      device=mixture.device))
        return mixture.permute(0, 2, 3, 4, 1)

    def _attn_mask(self, prob: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
        valid = agent_valid[:, None, None, :]
        m = (prob.detach() > self.thr) & valid
        return m | (~m.any(dim=-1, keepdim=True) & valid)

    def forward(self, q_b, q_agent, agent_valid, joint_valid, q_modes, traj_occ, scores, agent_size=None):
        cfg = self.cfg
        b = q_b.shape[0]
        L = cfg.occ_scales
        q_occ = self.query_mlp(torch.cat((self.grid_pe.expand_as(q_b), q_b), dim=-1))   # (B, h, w, D)
        q_cf = q_occ.permute(0, 3, 1, 2)
        states = []
        for l in range(L):
            pooled = q_cf if self.hw[l] == cfg.decode_hw else F.adaptive_avg_pool2d(q_cf, self.hw[l])
            states.append(self.scale_proj[l](pooled.permute(0, 2, 3, 1)))
        h_traj = self.fusion(q_modes, traj_occ, scores, q_agent)                      # (B, T, N, D)
        mask_keys = [mlp(h_traj) for mlp in self.mask_mlps] if cfg.occ_attention_mask else None
        occ_keys = self.occ_mlp(h_traj) if cfg.occ_agent_conditioned else None
        plain_mask = agent_valid[:, None, None, :].expand(b, 1, 1, agent_valid.shape[1])
        mask_logits: list[list[torch.Tensor]] = [[] for _ in range(L)]
        occ_logits = []
        for t in range(cfg.num_occ_frames):
            h_t = h_traj[:, t]
            prob = None
            for l in range(L):
                q = states[l]
                if l > 0:
                    q = self.up_norm[l - 1](q + self.up_proj[l - 1](_resize(states[l - 1], self.hw[l])))
                if cfg.occ_attention_mask:
                    logit = torch.einsum("bhwc,bnc->bhwn", q, mask_keys[l][:, t])
                    if prob is None:
                        prob = torch.sigmoid(logit)
                        mask_logits[l].append(logit)
                    else:
                        prob = self.lam * _resize(prob, self.hw[l]) + (1 - self.lam) * torch.sigmoid(logit)
                        mask_logits[l].append(torch.logit(prob, eps=1e-6))
                    attn_mask = self._attn_mask(prob, agent_valid)
                else:
                    attn_mask = plain_mask.expand(b, self.hw[l][0], self.hw[l][1], agent_valid.shape[1])
                if l == 0:
                    if cfg.occ_global_integration:
                        hh, ww = self.hw[0]
                        q = self.global_layer(q.reshape(b, hh * ww, -1), h_t,
                                              attn_mask.reshape(b, hh * ww, -1)).view(b, hh, ww, -1)
                elif cfg.occ_local_integration:
                    q = self.local_layers[l - 1](q, h_t, attn_mask, shifted=bool(t % 2))
                states[l] = q
            if cfg.occ_agent_conditioned:
                occ_logits.append(torch.einsum("bhwc,bnc->bhwn", states[-1], occ_keys[:, t]))
            else:
                occ_logits.append(self.joint_head(states[-1])[..., 0])
        out = {"q_occ": q_occ,
               "mask_logits": [torch.stack(m, dim=1) for m in mask_logits] if cfg.occ_attention_mask else []}
        full = (cfg.grid_height, cfg.grid_width)
        logits = torch.stack(occ_logits, dim=1)
        if cfg.occ_agent_conditioned:
            t_occ, h, w, n = logits.shape[1:]
            count = joint_valid[:, None, None, None, :]
            up = F.interpolate(logits.permute(0, 1, 4, 2, 3).reshape(b, t_occ * n, h, w), size=full,
                               mode="bilinear", align_corners=False)
            up = up.view(b, t_occ, n, *full).permute(0, 1, 3, 4, 2)
            if cfg.occ_trajectory_prior:
                if agent_size is None:
                    raise ValueError("occ_trajectory_prior needs agent_size (B, N, 2)")
                up = up + self.prior_weight * self.trajectory_prior(traj_occ, scores, agent_size) + self.prior_bias
            empty = torch.full((), EMPTY_LOGIT, dtype=logits.dtype, device=logits.device)
            out["agent_logits_decode"] = logits
            out["agent_logits"] = up
            out["joint_logits_decode"] = torch.where(count, logits, empty).amax(dim=-1)
            out["joint_logits"] = torch.where(count, up, empty).amax(dim=-1)
        else:
            out["agent_logits_decode"] = None
            out["agent_logits"] = None
            out["joint_logits_decode"] = logits
            out["joint_logits"] = F.interpolate(logits, size=full, mode="bilinear", align_corners=False)
        return out

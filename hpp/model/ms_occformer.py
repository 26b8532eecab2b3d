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
  With ``occ_mask_prior`` (our addition, like the O^A prior below) every head's logits get
  ``w_l log(eps + maxpool_l(mixture)) + b_l``, the agents' marginal modes splatted onto the
  grid and max-pooled to the scale: the masks start where the agents are going instead of
  having to learn that from q . k (measured: ``docs/results/design/design_measurements.md``).
  Masks enter attention as ``M > mask_threshold`` (0.3), restricted to valid agents; a cell
  with no agent above the threshold attends to all valid agents (the official code's rule). The
  masks are computed from the queries *before* each stage (Mask2Former order). Returned: the
  blended masks as ``logit(M^l)`` (what the attention uses) and, for supervision, each scale's
  own head ``Q^l . MLP_l(H^t)^T`` (+ the mask prior; the logits of M^^l; M^^0 = M^0). The
  loss supervises the heads by default, or the blended masks as the paper with
  ``LossConfig.mask_supervision="blended"`` (see :mod:`hpp.losses.hpp_loss` for why).
* Logits are decoded at the decode grid and bilinearly upsampled to ``H x W``; the full-res
  joint logits are the max over agents of the upsampled per-agent logits. With
  ``occ_full_resolution`` off (our variant for large grids) O^A stays at the decode grid and
  only joint maps reach ``H x W`` (see :class:`~hpp.model.config.ModelConfig`).

Occupancy-flow heads (Waymo's benchmark, paper Table 5; both off by default). What the paper
specifies: per-frame occupancy decoded from the per-frame joint features Q^{L,t}_occ, and that
HPP is scored on observed / occluded occupancy and flow (Table 5). What is ours, since the paper
gives no head for them:

* ``occ_occluded_head``: a linear head on Q^{L,t}_occ -> occluded-occupancy logits at the
  decode grid, upsampled bilinearly. Occluded agents (not valid now) have no agent slot, so eq. 3
  cannot produce them; a per-cell head is what the paper's design leaves.
* ``occ_flow_head``: an MLP on Q^{L,t}_occ -> backward flow (d_col, d_row) in units of
  ``offset_scale_m`` (converted to cells of the full grid), upsampled bilinearly (values are
  in full-grid cells, so the upsampling does not rescale them),
  plus with ``occ_flow_prior`` the displacement field of the marginal modes: at cell c,
  ``sum_{a,m} w_{a,m}(c) d_{a,m,t} / (eps + sum w)``, ``w`` the trajectory prior's bumps of the
  agents that count in O and ``d_{a,m,t}`` the mode's move from the flow origin (frame t minus
  ``flow_interval`` steps; the current position for the first frame) to frame t, in cells
  (``d_col = (y_t - y_o) ppm``, ``d_row = (x_t - x_o) ppm``: the grid's row grows backwards,
  its column to the right). The learned head starts at zero, i.e. at the modes' flow. The bump
  weights are detached like the occupancy priors; the displacements are not, so the flow loss
  also trains the modes' motion (see :meth:`MSOccFormer.flow_displacement` for why). The
  Gaussian factors separate as the prior's do, so the field is one ``(H x N M) @ (N M x W)``
  product per frame, with no per-agent tensor at full resolution.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from hpp.layers import MLP, SWMCABlock, TransformerDecoderLayer, sine_embed_2d
from hpp.layers.resample import max_pool_to, upsample_bilinear
from hpp.model.config import ModelConfig
from hpp.model.fusion import MarginalFusion, grid_cell_positions
from hpp.model.outputs import OccFormerOutput

#: Logit used where no agent counts in the joint occupancy.
EMPTY_LOGIT = -1.0e4
#: Initial bias of the occluded-occupancy head: logit(0.01), about the rate of occluded cells
#: near agents, so the head does not start at p = 0.5 on every cell.
OCCLUDED_BIAS_INIT = -4.6
#: ``eps`` of the flow prior's normalisation ``sum w d / (eps + sum w)`` (the prior's floor).
FLOW_PRIOR_EPS = 1e-4
#: The trajectory mixture's Gaussian factors are ``exp(max(-40, -d^2 / 2 s^2))``: no subnormal
#: floats (a product of two floored factors, 1.8e-35, is still a normal float32).
MIXTURE_MIN_EXPONENT = 40.0


def _resize(x: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a channels-last ``(B, h, w, C)`` grid."""
    if tuple(x.shape[1:3]) == tuple(hw):
        return x
    y = F.interpolate(x.permute(0, 3, 1, 2), size=hw, mode="bilinear", align_corners=False)
    return y.permute(0, 2, 3, 1)


def log_prior(mixture: torch.Tensor) -> torch.Tensor:
    """``log(1e-4 + mixture)``, **in place** (the mixture never needs a gradient and is the
    largest tensor of the module): the floor keeps cells far from every mode at a finite logit."""
    return mixture.add_(1e-4).log_()


def _heads(dim: int, max_heads: int) -> int:
    h = max(1, min(max_heads, dim // 16))
    while dim % h:
        h -= 1
    return h


class MSOccFormer(nn.Module):
    """``forward(q_b, q_agent, agent_valid, joint_valid, q_modes, traj_occ, scores, agent_size)
    -> OccFormerOutput``.

    Inputs: ``q_b (B, h, w, D)``; ``q_agent (B, N, D)``; ``agent_valid (B, N)``;
    ``joint_valid (B, N)`` agents that count in the joint occupancy; ``q_modes (B, N, M, D)``,
    ``traj_occ (B, N, M, T_occ, 2)`` and ``scores (B, N, M)`` of GTFormer level 0;
    ``agent_size (B, N, 2)`` [length, width] (for the trajectory prior); ``traj_origin
    (B, N, M, T_occ, 2)`` each mode's position at every frame's flow origin (``flow_interval``
    steps earlier, the current position for the first frame; for the flow prior).
    Returns an :class:`~hpp.model.outputs.OccFormerOutput` (its fields are documented there).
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
        self.fusion = MarginalFusion(
            cfg,
            cfg.num_occ_frames,
            per_step=True,
            score_scaling=cfg.occ_score_scaling,
            motion_fusion=cfg.occ_motion_fusion,
        )
        if cfg.occ_attention_mask:
            self.mask_mlps = nn.ModuleList(MLP(d, d, dims[l]) for l in range(L))
        if cfg.occ_global_integration:
            self.global_layer = TransformerDecoderLayer(
                dims[0], _heads(dims[0], cfg.num_heads), dims[0] * cfg.occ_ffn_ratio, kdim=d, dropout=cfg.dropout
            )
        if cfg.occ_local_integration:
            self.local_layers = nn.ModuleList(
                SWMCABlock(
                    dims[l],
                    d,
                    _heads(dims[l], cfg.num_heads),
                    dims[l] * cfg.occ_ffn_ratio,
                    self.hw[l],
                    cfg.window,
                    cfg.dropout,
                )
                for l in range(1, L)
            )
        if cfg.occ_agent_conditioned:
            self.occ_mlp = MLP(d, d, dims[-1])
        else:
            self.joint_head = nn.Linear(dims[-1], 1)
        # Which priors run (the O^A prior's parameters exist with the switch alone, as checkpoints
        # of the Table 9 row 3 ablation have them).
        self.use_trajectory_prior = cfg.occ_trajectory_prior and cfg.occ_agent_conditioned
        self.use_mask_prior = cfg.occ_mask_prior and cfg.occ_attention_mask
        if self.use_trajectory_prior or self.use_mask_prior:
            cell_xy = grid_cell_positions(cfg, (cfg.grid_height, cfg.grid_width))
            # x depends on the row only and y on the column only (hpp.config's convention), so
            # the Gaussian bumps factor into a row term times a column term.
            self.register_buffer("row_x", cell_xy[:, 0, 0].contiguous(), persistent=False)
            self.register_buffer("col_y", cell_xy[0, :, 1].contiguous(), persistent=False)
        if cfg.occ_trajectory_prior:
            self.prior_weight = nn.Parameter(torch.ones(()))
            self.prior_bias = nn.Parameter(torch.zeros(()))
        if self.use_mask_prior:
            # One learned weight and offset per scale, as the O^A prior's.
            self.mask_prior_weight = nn.Parameter(torch.ones(L))
            self.mask_prior_bias = nn.Parameter(torch.zeros(L))
        self.full_res = cfg.occ_full_resolution
        self.use_flow_prior = cfg.occ_flow_head and cfg.occ_flow_prior
        if self.use_flow_prior and not (self.use_trajectory_prior or self.use_mask_prior):
            cell_xy = grid_cell_positions(cfg, (cfg.grid_height, cfg.grid_width))
            self.register_buffer("row_x", cell_xy[:, 0, 0].contiguous(), persistent=False)
            self.register_buffer("col_y", cell_xy[0, :, 1].contiguous(), persistent=False)
        # The heads are built last, so every other module draws the same initial weights with
        # them on or off.
        if cfg.occ_occluded_head:
            self.occluded_head = nn.Linear(dims[-1], 1)
            nn.init.constant_(self.occluded_head.bias, OCCLUDED_BIAS_INIT)
        if cfg.occ_flow_head:
            self.flow_unit = cfg.offset_scale_m * cfg.pixels_per_meter  # cells
            self.flow_head = MLP(dims[-1], dims[-1], 2)
            # The residual on the modes' flow starts at zero.
            nn.init.zeros_(self.flow_head.net[-1].weight)
            nn.init.zeros_(self.flow_head.net[-1].bias)

    def trajectory_mixture(
        self, traj_occ: torch.Tensor, scores: torch.Tensor, agent_size: torch.Tensor
    ) -> torch.Tensor:
        """``sum_m p_m exp(-|c - y_m,t|^2 / (2 s^2))`` per cell ``c`` of the full grid:
        ``(B, T_occ, N, H, W)`` (agents before the grid), in [0, 1]; ``s`` = half the geometric
        mean of the agent's length and width (at least 0.5 m), so the bump covers about the
        agent's box. Trajectories and scores are detached: the priors condition the occupancy,
        they do not train the trajectories.

        The isotropic Gaussian separates, ``exp(-dx^2/2s^2) exp(-dy^2/2s^2)``, so the mixture is
        one batched ``(H x M) @ (M x W)`` product per agent and frame instead of an
        ``(N, M, T, H, W)`` tensor of squared distances (about 30x fewer element-wise ops).

        The result is a view whose memory is ordered ``(T, N, B, H, W)``: the layout of the
        upsampled per-agent logits it is added to (:func:`hpp.layers.resample.upsample_bilinear`
        of ``(B, T N, h, w)``), so that the tail's element-wise ops run on matching planes."""
        row_term, col_term = self.mixture_factors(traj_occ, scores, agent_size)
        b, n, t, m, height = row_term.shape
        width = col_term.shape[-1]
        # (T N B, H, M) @ (T N B, M, W): the small factors are permuted, not the product.
        mixture = torch.bmm(
            row_term.permute(2, 1, 0, 4, 3).reshape(t * n * b, height, m),
            col_term.permute(2, 1, 0, 3, 4).reshape(t * n * b, m, width),
        )
        return mixture.view(t, n, b, height, width).permute(2, 0, 1, 3, 4)  # (B, T, N, H, W)

    def mixture_factors(
        self, traj_occ: torch.Tensor, scores: torch.Tensor, agent_size: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The separable factors of :meth:`trajectory_mixture`: ``row (B, N, T_occ, M, H)``
        ``p_m exp(-(x_row - x_m,t)^2 / 2 s^2)`` and ``col (B, N, T_occ, M, W)``
        ``exp(-(y_col - y_m,t)^2 / 2 s^2)`` over the full grid's rows and columns (detached)."""
        prob = scores.detach().softmax(-1)  # (B, N, M)
        spread = (0.5 * (agent_size[..., 0] * agent_size[..., 1]).clamp(min=0).sqrt()).clamp(min=0.5)
        inv_two_var = (0.5 / spread.pow(2))[:, :, None, None, None]  # (B, N, 1, 1, 1)
        traj = traj_occ.detach().transpose(2, 3)  # (B, N, T, M, 2)
        # The exponent is floored at -MIXTURE_MIN_EXPONENT: most cells are far from every mode,
        # and exp of a large negative number is a subnormal float, which x86 CPUs compute and
        # multiply ~10x slower. The floor adds at most exp(-40) = 4e-18 to a factor, against the
        # prior's 1e-4.
        row_arg = (-(self.row_x - traj[..., 0:1]).pow(2) * inv_two_var).clamp_(min=-MIXTURE_MIN_EXPONENT)
        col_arg = (-(self.col_y - traj[..., 1:2]).pow(2) * inv_two_var).clamp_(min=-MIXTURE_MIN_EXPONENT)
        row_term = row_arg.exp_()  # (B, N, T, M, H)
        col_term = col_arg.exp_()  # (B, N, T, M, W)
        row_term = row_term * prob[:, :, None, :, None]
        return row_term, col_term

    @staticmethod
    def pooled_mixture(row: torch.Tensor, col: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        """The mixture max-pooled to an ``h x w`` grid, from its factors (``occ_full_resolution``
        off): ``sum_m max_rows(row_m) max_cols(col_m)`` per coarse cell, ``(B, T_occ, N, h, w)``.
        Exact for one mode (the bump is a product of a row and a column term); with several
        modes an upper bound of the max of the sum that stays in [0, 1]. No full-grid tensor."""
        b, n, t, m, height = row.shape
        width = col.shape[-1]
        r = F.adaptive_max_pool1d(row.reshape(-1, 1, height), hw[0]).view(b, n, t, m, hw[0])
        c = F.adaptive_max_pool1d(col.reshape(-1, 1, width), hw[1]).view(b, n, t, m, hw[1])
        return torch.einsum("bntmh,bntmw->btnhw", r, c)

    @staticmethod
    def joint_fields(
        row: torch.Tensor, col: torch.Tensor, joint_valid: torch.Tensor, displacement: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Sums over the agents that count and their modes, at every full-grid cell, without a
        per-agent tensor: ``(B, T_occ, H, W, C)``, channel 0 the summed mixture
        ``sum_{a,m} w_{a,m}(c)`` and, with ``displacement (B, N, T_occ, M, 2)``, channels 1-2
        ``sum_{a,m} w_{a,m}(c) d_{a,m}`` (the flow prior's numerator)."""
        w = row * joint_valid[:, :, None, None, None].to(row.dtype)  # (B, N, T, M, H)
        parts = [w]
        if displacement is not None:
            parts += [w * displacement[..., 0:1], w * displacement[..., 1:2]]
        return torch.einsum("bntmhc,bntmw->bthwc", torch.stack(parts, dim=-1), col)

    def trajectory_prior(self, traj_occ: torch.Tensor, scores: torch.Tensor, agent_size: torch.Tensor) -> torch.Tensor:
        """The O^A prior ``log(eps + mixture)``, eps = 1e-4: ``(B, T_occ, N, H, W)``."""
        return log_prior(self.trajectory_mixture(traj_occ, scores, agent_size))

    def mask_priors(self, mixture: torch.Tensor) -> list[torch.Tensor]:
        """The attention-mask priors, per scale coarsest first ``(B, T_occ, h_l, w_l, N)``:
        ``log(eps + max over the cell's pixels of the mixture)``. Max-pooled as the masks'
        targets are (a coarse cell is occupied if any of its pixels is)."""
        out = []
        source = mixture
        # Finest scale first, each coarser one pooled from the last when its windows nest in
        # the last's (a max of maxes over nested windows is the max): one full-grid pass.
        for h, w in reversed(self.hw):
            nested = source.shape[-2] % h == 0 and source.shape[-1] % w == 0
            pooled = max_pool_to(source if nested else mixture, (h, w))  # (B, T, N, h, w)
            source = pooled
            out.append(log_prior(pooled.clone()).permute(0, 1, 3, 4, 2))
        return out[::-1]

    def flow_displacement(self, traj_occ: torch.Tensor, traj_origin: torch.Tensor) -> torch.Tensor:
        """``(B, N, T_occ, M, 2)`` each mode's backward displacement (d_col, d_row) in cells from
        frame t to its flow origin. Unlike the occupancy priors (and the flow prior's bump
        weights) it keeps its gradient: the flow loss then also trains the modes' motion between
        frames. Detached, every update of the shared layers moved the trajectories, hence the
        prior, in a direction the flow loss's gradient could not see: on real batches of
        ``womd_occflow_small`` 15 steps on the flow loss alone *raised* it (9.97 -> 10.6 cells),
        with the gradient they lower it (9.97 -> 8.3, 13.5 -> 9.9)."""
        ppm = self.cfg.pixels_per_meter
        move = (traj_occ - traj_origin) * ppm  # (B, N, M, T, 2)
        # row = ego_row - x ppm, col = ego_col - y ppm: origin minus now in cells.
        return torch.stack((move[..., 1], move[..., 0]), dim=-1).transpose(2, 3)

    def _attn_mask(self, prob: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
        valid = agent_valid[:, None, None, :]
        m = (prob.detach() > self.thr) & valid
        return m | (~m.any(dim=-1, keepdim=True) & valid)

    def forward(
        self, q_b, q_agent, agent_valid, joint_valid, q_modes, traj_occ, scores, agent_size=None, traj_origin=None
    ) -> OccFormerOutput:
        cfg = self.cfg
        b = q_b.shape[0]
        L = cfg.occ_scales
        q_occ = self.query_mlp(torch.cat((self.grid_pe.expand_as(q_b), q_b), dim=-1))  # (B, h, w, D)
        q_cf = q_occ.permute(0, 3, 1, 2)
        states = []
        for l in range(L):
            pooled = q_cf if self.hw[l] == cfg.decode_hw else F.adaptive_avg_pool2d(q_cf, self.hw[l])
            states.append(self.scale_proj[l](pooled.permute(0, 2, 3, 1)))
        h_traj = self.fusion(q_modes, traj_occ, scores, q_agent)  # (B, T, N, D)
        mask_keys = [mlp(h_traj) for mlp in self.mask_mlps] if cfg.occ_attention_mask else None
        occ_keys = self.occ_mlp(h_traj) if cfg.occ_agent_conditioned else None
        # Agent-side keys/values of every stage, for all frames in one projection each.
        global_kv = self.global_layer.project_memory(h_traj) if cfg.occ_global_integration else None
        local_kv = [layer.project_agents(h_traj) for layer in self.local_layers] if cfg.occ_local_integration else None
        if (self.use_trajectory_prior or self.use_mask_prior or self.use_flow_prior) and agent_size is None:
            raise ValueError(
                "the occupancy priors (occ_trajectory_prior, occ_mask_prior, occ_flow_prior) need agent_size (B, N, 2)"
            )
        if self.use_flow_prior and traj_origin is None:
            raise ValueError(
                "occ_flow_prior needs traj_origin (B, N, M, T_occ, 2), the modes' positions at each frame's flow origin"
            )
        mixture = mask_prior = factors = None
        if self.use_flow_prior or (not self.full_res and (self.use_trajectory_prior or self.use_mask_prior)):
            # The separable factors (B, N, T, M, H|W): the decode-grid priors and the full-grid
            # joint fields are built from them, never from a per-agent full-grid tensor.
            factors = self.mixture_factors(traj_occ, scores, agent_size)
        if self.use_mask_prior and self.full_res:
            mixture = self.trajectory_mixture(traj_occ, scores, agent_size)  # (B, T, N, H, W)
            # Weighted once per scale; the offset is added per frame (same order as w * p + b).
            mask_prior = [w * p for w, p in zip(self.mask_prior_weight, self.mask_priors(mixture))]
            if not self.use_trajectory_prior:
                mixture = None
        elif self.use_mask_prior:
            mask_prior = [
                w * log_prior(self.pooled_mixture(*factors, hw)).permute(0, 1, 3, 4, 2)
                for w, hw in zip(self.mask_prior_weight, self.hw)
            ]
        plain_mask = agent_valid[:, None, None, :].expand(b, 1, 1, agent_valid.shape[1])
        # Per scale and frame: the coarsest scale's mask logits, the finer scales' blended mask
        # probabilities (turned into logits once, after the loop), every scale's own head logits
        # and the finest states.
        mask_terms: list[list[torch.Tensor]] = [[] for _ in range(L)]
        head_terms: list[list[torch.Tensor]] = [[] for _ in range(L)]
        finest = []
        for t in range(cfg.num_occ_frames):
            prob = None
            for l in range(L):
                q = states[l]
                if l > 0:
                    q = self.up_norm[l - 1](q + self.up_proj[l - 1](_resize(states[l - 1], self.hw[l])))
                if cfg.occ_attention_mask:
                    logit = torch.einsum("bhwc,bnc->bhwn", q, mask_keys[l][:, t])
                    if mask_prior is not None:
                        logit = logit + mask_prior[l][:, t] + self.mask_prior_bias[l]
                    if l > 0:  # M^^0 is M^0 itself
                        head_terms[l].append(logit)
                    if prob is None:
                        prob = torch.sigmoid(logit)
                        mask_terms[l].append(logit)
                    else:
                        prob = self.lam * _resize(prob, self.hw[l]) + (1 - self.lam) * torch.sigmoid(logit)
                        mask_terms[l].append(prob)
                    attn_mask = self._attn_mask(prob, agent_valid)
                else:
                    attn_mask = plain_mask.expand(b, self.hw[l][0], self.hw[l][1], agent_valid.shape[1])
                if l == 0:
                    if cfg.occ_global_integration:
                        hh, ww = self.hw[0]
                        q = self.global_layer(
                            q.reshape(b, hh * ww, -1),
                            None,
                            attn_mask.reshape(b, hh * ww, -1),
                            memory_kv=tuple(x[:, t] for x in global_kv),
                        ).view(b, hh, ww, -1)
                elif cfg.occ_local_integration:
                    q = self.local_layers[l - 1](
                        q, None, attn_mask, shifted=bool(t % 2), agent_kv=tuple(x[:, t] for x in local_kv[l - 1])
                    )
                states[l] = q
            finest.append(states[-1])
        mask_logits, head_logits = [], []
        if cfg.occ_attention_mask:
            mask_logits = [torch.stack(m, dim=1) for m in mask_terms]  # (B, T, h_l, w_l, N)
            mask_logits[1:] = [torch.logit(p, eps=1e-6) for p in mask_logits[1:]]
            head_logits = [mask_logits[0]] + [torch.stack(m, dim=1) for m in head_terms[1:]]
        full = (cfg.grid_height, cfg.grid_width)
        finest = torch.stack(finest, dim=1)  # (B, T, h, w, C)
        fields = None
        if factors is not None and (
            self.use_flow_prior or (not self.full_res and self.use_trajectory_prior and cfg.occ_agent_conditioned)
        ):
            displacement = self.flow_displacement(traj_occ, traj_origin) if self.use_flow_prior else None
            fields = self.joint_fields(*factors, joint_valid, displacement)  # (B, T, H, W, 1|3)
        if cfg.occ_agent_conditioned and self.full_res:
            # Eq. 3 for all frames at once. The tail works in (B, T, N, h|H, w|W) so that the
            # upsampling, the prior and the max over agents run on contiguous memory; the
            # (B, T, h|H, w|W, N) outputs are views.
            logits = torch.einsum("bthwc,btnc->btnhw", finest, occ_keys)  # (B, T, N, h, w)
            t_occ, n, h, w = logits.shape[1:]
            # The prior's bias goes in before the upsampling (bilinear weights sum to one).
            src = logits + self.prior_bias if self.use_trajectory_prior else logits
            up = upsample_bilinear(src.view(b, t_occ * n, h, w), full).view(b, t_occ, n, *full)
            if self.use_trajectory_prior:
                if mixture is None:  # built here, not held through the frame loop
                    mixture = self.trajectory_mixture(traj_occ, scores, agent_size)
                up = torch.addcmul(up, log_prior(mixture), self.prior_weight)
            empty = torch.full((), EMPTY_LOGIT, dtype=logits.dtype, device=logits.device)
            count = joint_valid[:, None, :, None, None]
            agent_logits_decode = logits.permute(0, 1, 3, 4, 2)
            agent_logits = up.permute(0, 1, 3, 4, 2)
            joint_logits_decode = torch.where(count, logits, empty).amax(dim=2)
            joint_logits = torch.where(count, up, empty).amax(dim=2)
        elif cfg.occ_agent_conditioned:
            # occ_full_resolution off: O^A (eq. 3 + the prior max-pooled to the decode grid) at
            # the decode grid only; the full-grid O swaps the max over agents and the prior's
            # sum: Up(max_A e_A + b) + w log(eps + min(1, sum_A mixture_A)).
            logits = torch.einsum("bthwc,btnc->btnhw", finest, occ_keys)  # (B, T, N, h, w)
            h, w = logits.shape[-2:]
            empty = torch.full((), EMPTY_LOGIT, dtype=logits.dtype, device=logits.device)
            count = joint_valid[:, None, :, None, None]
            if self.use_trajectory_prior:
                agent_dec = torch.addcmul(
                    logits + self.prior_bias, log_prior(self.pooled_mixture(*factors, (h, w))), self.prior_weight
                )
                base = torch.where(count, logits, empty).amax(dim=2) + self.prior_bias  # (B, T, h, w)
                up = F.interpolate(base, size=full, mode="bilinear", align_corners=False)
                joint = torch.addcmul(up, log_prior(fields[..., 0].clamp(max=1.0)), self.prior_weight)
                joint_logits = torch.where(joint_valid.any(dim=1)[:, None, None, None], joint, empty)
            else:
                agent_dec = logits
                joint_logits = F.interpolate(
                    torch.where(count, logits, empty).amax(dim=2), size=full, mode="bilinear", align_corners=False
                )
            agent_logits_decode = agent_dec.permute(0, 1, 3, 4, 2)
            agent_logits = None
            joint_logits_decode = torch.where(count, agent_dec, empty).amax(dim=2)
        else:
            logits = self.joint_head(finest)[..., 0]  # (B, T, h, w)
            agent_logits_decode = agent_logits = None
            joint_logits_decode = logits
            joint_logits = F.interpolate(logits, size=full, mode="bilinear", align_corners=False)
        occluded_logits = flow = None
        if cfg.occ_occluded_head:
            occluded_logits = F.interpolate(
                self.occluded_head(finest)[..., 0], size=full, mode="bilinear", align_corners=False
            )  # (B, T, H, W)
        if cfg.occ_flow_head:
            head = self.flow_head(finest)  # (B, T, h, w, 2)
            t_occ, h, w = head.shape[1:4]
            up = F.interpolate(
                head.permute(0, 1, 4, 2, 3).reshape(b, t_occ * 2, h, w), size=full, mode="bilinear", align_corners=False
            )
            # In units of offset_scale_m (as the trajectory decoders' offsets): with Adam this
            # sets how fast flows of several cells are learned.
            flow = up.view(b, t_occ, 2, *full).permute(0, 1, 3, 4, 2) * self.flow_unit  # (B, T, H, W, 2)
            if self.use_flow_prior:
                flow = flow + fields[..., 1:3] / (fields[..., 0:1] + FLOW_PRIOR_EPS)
        return OccFormerOutput(
            q_occ=q_occ,
            joint_logits_decode=joint_logits_decode,
            joint_logits=joint_logits,
            agent_logits_decode=agent_logits_decode,
            agent_logits=agent_logits,
            mask_logits=mask_logits,
            mask_head_logits=head_logits,
            occluded_logits=occluded_logits,
            flow=flow,
        )

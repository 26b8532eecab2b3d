"""Safety guidance: hybrid predictions -> Gaussian potential field sources (paper's c^safe).

Two kinds of sources, both per plan step t:

* **Occupancy cells** of the joint occupancy O_hat. Each occupancy frame keeps its top-K cells
  (``RefineConfig.occupancy_top_k``) with probability above ``occupancy_threshold``; a cell
  (row, col) becomes the point x = (ego_row - row) / ppm, y = (ego_col - col) / ppm (the grid
  convention of :mod:`hpp.config`) weighted by ``alpha_occupancy * probability``. Plan step t
  (1-based) uses the occupancy frame whose step in ``occupancy_frames`` is nearest to t (ties go
  to the earlier frame; steps past the last frame use the last frame).
* **Marginal prediction modes** of every valid agent except slot 0 (the ego), weighted by
  ``alpha_motion * p(mode)`` (``"full"``) or ``alpha_motion`` for each agent's most likely
  mode only (``"most_likely"``). Steps past the prediction horizon have no source.

A source only counts when it is within D1 (cells) / D2 (modes) of the *input* plan point of
the same step; the mask is computed once, so the cost is smooth during the optimisation.
The field at a plan point p is ``c_t = sum_k w_k exp(-|p - o_k|^2 / (2 sigma_k^2))``.
Non-finite predictions, scores or probabilities are ignored (weight 0), never propagated.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from hpp.refine.config import RefineConfig


@dataclass
class FieldSources:
    """Potential field sources per plan step.

    Attributes:
        positions: ``(B, T, K, 2)`` source xy in the ego frame (0 where unused).
        weights: ``(B, T, K)`` amplitude (alpha * probability), 0 where masked or unused.
        gamma: ``(B, T, K)`` ``1 / (2 sigma^2)`` of each source.
        sanitized: ``(B,)`` bool, some non-finite input was ignored for this sample.
    """
    positions: torch.Tensor
    weights: torch.Tensor
    gamma: torch.Tensor
    sanitized: torch.Tensor

    @property
    def num_sources(self) -> int:
        return int(self.positions.shape[2])


def occupancy_frame_for_steps(occupancy_frames: Sequence[int], num_steps: int,
                              device: torch.device | None = None) -> torch.Tensor:
    """``(T,)`` int64 index of the occupancy frame used by each plan step (nearest step,
    ties to the earlier frame)."""
    frames = torch.as_tensor(list(occupancy_frames), dtype=torch.float64, device=device)
    steps = torch.arange(1, num_steps + 1, dtype=torch.float64, device=device)
    return (steps[:, None] - frames[None]).abs().argmin(dim=1)


def occupancy_sources(occupancy: torch.Tensor, occupancy_frames: Sequence[int], num_steps: int,
                      pixels_per_meter: float, ego_row: int, ego_col: int, top_k: int,
                      threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Occupied cells as coordinates.

    Args:
        occupancy: ``(B, T_occ, H, W)`` probabilities.
    Returns:
        positions ``(B, T, K, 2)``, probabilities ``(B, T, K)`` (0 at or below ``threshold``)
        and ``sanitized (B,)`` (non-finite probabilities were zeroed).
    """
    B, T_occ, H, W = occupancy.shape
    if len(occupancy_frames) != T_occ:
        raise ValueError(f"occupancy has {T_occ} frames but occupancy_frames lists "
                         f"{len(occupancy_frames)}")
    finite = torch.isfinite(occupancy)
    sanitized = ~finite.flatten(1).all(dim=1)
    occ = torch.where(finite, occupancy, torch.zeros_like(occupancy)).clamp(0.0, 1.0)
    k = min(top_k, H * W)
    probs, flat_index = torch.topk(occ.flatten(2), k, dim=2)               # (B, T_occ, k)
    probs = torch.where(probs > threshold, probs, torch.zeros_like(probs))
    row = torch.div(flat_index, W, rounding_mode="floor").to(occ.dtype)
    col = (flat_index % W).to(occ.dtype)
    xy = torch.stack(((ego_row - row) / pixels_per_meter, (ego_col - col) / pixels_per_meter), -1)
    frame = occupancy_frame_for_steps(occupancy_frames, num_steps, occupancy.device)
    return xy[:, frame], probs[:, frame], sanitized


def mode_probabilities(scores: torch.Tensor, scores_are_logits: bool | None) -> torch.Tensor:
    """``scores (B, N_A, M)`` -> probabilities; ``None`` auto-detects per agent."""
    finite = torch.isfinite(scores)
    clean = torch.where(finite, scores, torch.full_like(scores, -1e4))
    soft = torch.softmax(clean, dim=-1)
    if scores_are_logits is True:
        probs = soft
    elif scores_are_logits is False:
        probs = torch.where(finite, scores, torch.zeros_like(scores)).clamp_min(0.0)
    else:
        looks_like_probs = ((scores >= 0) & (scores <= 1) & finite).all(-1) & \
            ((scores.sum(-1) - 1).abs() < 1e-3)
        probs = torch.where(looks_like_probs[..., None], clean.clamp_min(0.0), soft)
    return torch.where(finite.all(-1, keepdim=True), probs, torch.zeros_like(probs))


def motion_sources(predictions: torch.Tensor, scores: torch.Tensor, agent_valid: torch.Tensor,
                   num_steps: int, guidance: str, scores_are_logits: bool | None,
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mode points of the other agents as sources.

    Args:
        predictions: ``(B, N_A, M, T_pred, 2)`` mode means (slot 0 = ego, excluded).
        scores: ``(B, N_A, M)`` probabilities or logits.
        agent_valid: ``(B, N_A)`` bool.
        guidance: ``"full"`` or ``"most_likely"``.
    Returns:
        positions ``(B, T, (N_A-1)*M, 2)``, weights ``(B, T, (N_A-1)*M)`` (mode probability, or 1
        for the most likely mode) and ``sanitized (B,)``.
    """
    B, N_A, M, T_pred, _ = predictions.shape
    if scores.shape != (B, N_A, M) or agent_valid.shape != (B, N_A):
        raise ValueError(f"scores {tuple(scores.shape)} / agent_valid {tuple(agent_valid.shape)} "
                         f"do not match predictions {tuple(predictions.shape)}")
    pred = predictions[:, 1:]
    prob = mode_probabilities(scores[:, 1:], scores_are_logits)             # (B, N_A-1, M)
    if guidance == "most_likely":
        best = prob.argmax(dim=-1, keepdim=True)
        prob = torch.zeros_like(prob).scatter_(-1, best, 1.0)
    valid = agent_valid[:, 1:].bool()
    point_finite = torch.isfinite(pred).all(-1)                             # (B, N_A-1, M, T)
    sanitized = (~point_finite & valid[..., None, None]).flatten(1).any(1) | \
        (~torch.isfinite(scores[:, 1:]) & valid[..., None]).flatten(1).any(1)
    pred = torch.where(point_finite[..., None], pred, torch.zeros_like(pred))
    weight = prob[..., None] * (valid[..., None, None] & point_finite).to(pred.dtype)
    T_use = min(num_steps, T_pred)
    pos = pred[:, :, :, :T_use].permute(0, 3, 1, 2, 4).reshape(B, T_use, -1, 2)
    w = weight[:, :, :, :T_use].permute(0, 3, 1, 2).reshape(B, T_use, -1)
    if T_use < num_steps:  # past the prediction horizon: no source
        pad = num_steps - T_use
        pos = torch.cat((pos, pos.new_zeros(B, pad, pos.shape[2], 2)), 1)
        w = torch.cat((w, w.new_zeros(B, pad, w.shape[2])), 1)
    return pos, w, sanitized


def build_field_sources(plan_xy: torch.Tensor, cfg: RefineConfig,
                        predictions: torch.Tensor | None, scores: torch.Tensor | None,
                        agent_valid: torch.Tensor | None, occupancy: torch.Tensor | None,
                        occupancy_frames: Sequence[int] | None, pixels_per_meter: float,
                        ego_row: int, ego_col: int) -> FieldSources:
    """All sources for the plan ``plan_xy (B, T, 2)``, masked by D1/D2 around it and compacted
    to the largest number of live sources of any (sample, step)."""
    B, T, _ = plan_xy.shape
    dtype, device = plan_xy.dtype, plan_xy.device
    positions, weights, gammas = [], [], []
    sanitized = torch.zeros(B, dtype=torch.bool, device=device)
    if cfg.use_occupancy and occupancy is not None and occupancy.numel() > 0:
        if occupancy_frames is None:
            raise ValueError("occupancy needs occupancy_frames")
        pos, prob, bad = occupancy_sources(occupancy.to(dtype), occupancy_frames, T,
                                           pixels_per_meter, ego_row, ego_col,
                                           cfg.occupancy_top_k, cfg.occupancy_threshold)
        near = (pos - plan_xy[:, :, None]).norm(dim=-1) < cfg.d1_occupancy
        positions.append(pos)
        weights.append(cfg.alpha_occupancy * prob * near.to(dtype))
        gammas.append(torch.full_like(prob, 0.5 / cfg.sigma_occupancy ** 2))
        sanitized |= bad
    if cfg.motion_guidance != "none" and predictions is not None and predictions.shape[1] > 1 \
            and predictions.shape[2] > 0:
        if scores is None or agent_valid is None:
            raise ValueError("predictions need scores and agent_valid")
        pos, prob, bad = motion_sources(predictions.to(dtype), scores.to(dtype), agent_valid, T,
                                        cfg.motion_guidance, cfg.scores_are_logits)
        near = (pos - plan_xy[:, :, None]).norm(dim=-1) < cfg.d2_motion
        positions.append(pos)
        weights.append(cfg.alpha_motion * prob * near.to(dtype))
        gammas.append(torch.full_like(prob, 0.5 / cfg.sigma_motion ** 2))
        sanitized |= bad
    if not positions:
        empty = plan_xy.new_zeros(B, T, 0)
        return FieldSources(plan_xy.new_zeros(B, T, 0, 2), empty, empty, sanitized)
    pos = torch.cat(positions, 2)
    w = torch.cat(weights, 2)
    gamma = torch.cat(gammas, 2)
    # Compact: keep only as many sources per step as the busiest (sample, step) needs.
    live = int((w > 0).sum(-1).max().item()) if w.numel() else 0
    order = torch.argsort((w > 0).to(torch.int8), dim=2, descending=True, stable=True)[..., :live]
    pos = torch.gather(pos, 2, order[..., None].expand(B, T, live, 2))
    return FieldSources(pos, torch.gather(w, 2, order), torch.gather(gamma, 2, order), sanitized)


def field_value_and_grad(xy: torch.Tensor, sources: FieldSources
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Field ``c (B, T)`` at ``xy (B, T, 2)`` and its gradient ``(B, T, 2)``."""
    diff = xy[:, :, None] - sources.positions                                # (B, T, K, 2)
    e = sources.weights * torch.exp(-sources.gamma * (diff * diff).sum(-1))  # (B, T, K)
    value = e.sum(-1)
    grad = (-2.0 * (sources.gamma * e)[..., None] * diff).sum(2)
    return value, grad

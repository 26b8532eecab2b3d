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
the same step; the mask is computed once, so the cost is smooth during the optimisation. The
live sources are then compacted per step (K = the busiest step's count), which bounds the work
of every solver iteration. The field at a plan point p is
``c_t = sum_k w_k exp(-|p - o_k|^2 / (2 sigma_k^2))`` (the solver floors the exponent at -80,
i.e. contributions below ~2e-35 w_k).
Non-finite predictions, scores or probabilities are ignored (weight 0), never propagated; the
checks cost one pass over the inputs when they are finite.
"""
from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=64)
def _frame_index(occupancy_frames: tuple[int, ...], num_steps: int, device: torch.device
                 ) -> torch.Tensor:
    # Cached constant (a normal tensor even if first asked for under inference_mode).
    with torch.inference_mode(False):
        return occupancy_frame_for_steps(occupancy_frames, num_steps, device)


def occupied_cells(occupancy: torch.Tensor, top_k: int, threshold: float
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The occupied cells of each frame: the ``top_k`` most probable, those above ``threshold``.

    Args:
        occupancy: ``(B, T_occ, H, W)`` probabilities.
    Returns:
        flat cell index ``(B, T_occ, K)`` int64, probability ``(B, T_occ, K)`` (clamped to
        [0, 1]; 0 where at or below the threshold) and ``sanitized (B,)`` (non-finite
        probabilities were zeroed). K <= top_k is the largest count of occupied cells of any
        frame (the rest of the top-k list is empty everywhere and dropped).

    Non-finite values are zeroed first, but only when one pass finds any (a sum is finite iff
    its terms are, barring overflow, which then just takes the exact path).
    """
    B, T_occ, H, W = occupancy.shape
    device = occupancy.device
    flat = occupancy.flatten(2)                                                # (B, T_occ, HW)
    sanitized = torch.zeros(B, dtype=torch.bool, device=device)
    if not bool(torch.isfinite(flat.sum((1, 2))).all()):
        finite = torch.isfinite(flat)
        sanitized = ~finite.flatten(1).all(1)
        flat = torch.where(finite, flat, torch.zeros_like(flat))
    prob, index = torch.topk(flat, min(top_k, H * W), dim=2)      # sorted, most probable first
    occupied = prob > threshold
    K = int(occupied.sum(-1).max()) if occupied.numel() else 0
    prob = torch.where(occupied, prob.clamp(0.0, 1.0), torch.zeros_like(prob))
    return index[..., :K], prob[..., :K], sanitized


def _cell_xy(index: torch.Tensor, W: int, pixels_per_meter: float, ego_row: int, ego_col: int,
             dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego-frame (x, y) of flat cell indices (grid convention of :mod:`hpp.config`)."""
    cell = index.to(dtype)
    row = torch.floor(cell / W)                         # exact for grids below 2^24 cells
    col = cell - row * W
    return (ego_row - row) / pixels_per_meter, (ego_col - col) / pixels_per_meter


def occupancy_sources(occupancy: torch.Tensor, occupancy_frames: Sequence[int], num_steps: int,
                      pixels_per_meter: float, ego_row: int, ego_col: int, top_k: int,
                      threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Occupied cells as coordinates, per plan step.

    Args:
        occupancy: ``(B, T_occ, H, W)`` probabilities.
    Returns:
        positions ``(B, T, K, 2)``, probabilities ``(B, T, K)`` (0 in the padding) and
        ``sanitized (B,)`` (non-finite probabilities were zeroed); see :func:`occupied_cells`.
    """
    B, T_occ, H, W = occupancy.shape
    if len(occupancy_frames) != T_occ:
        raise ValueError(f"occupancy has {T_occ} frames but occupancy_frames lists "
                         f"{len(occupancy_frames)}")
    index, prob, sanitized = occupied_cells(occupancy, top_k, threshold)
    x, y = _cell_xy(index, W, pixels_per_meter, ego_row, ego_col, occupancy.dtype)
    frame = _frame_index(tuple(occupancy_frames), num_steps, occupancy.device)
    return torch.stack((x, y), -1)[:, frame], prob[:, frame], sanitized


def mode_probabilities(scores: torch.Tensor, scores_are_logits: bool | None) -> torch.Tensor:
    """``scores (B, N_A, M)`` -> probabilities; ``None`` auto-detects per agent (probabilities
    when they are in [0, 1] and sum to 1). Agents with a non-finite score get all zeros."""
    finite = torch.isfinite(scores)
    clean = torch.where(finite, scores, torch.full_like(scores, -1e4))
    return _mode_probabilities(clean, scores_are_logits, finite)


def _mode_probabilities(clean: torch.Tensor, scores_are_logits: bool | None,
                        finite: torch.Tensor | None) -> torch.Tensor:
    """:func:`mode_probabilities` of finite-cleaned scores (``finite=None``: all finite)."""
    if scores_are_logits is True:
        probs = torch.softmax(clean, dim=-1)
    elif scores_are_logits is False:
        probs = clean.clamp_min(0.0)
    else:
        looks_like_probs = ((clean >= 0) & (clean <= 1)).all(-1) & \
            ((clean.sum(-1) - 1).abs() < 1e-3)
        if finite is not None:
            looks_like_probs &= finite.all(-1)
        probs = torch.where(looks_like_probs[..., None], clean.clamp_min(0.0),
                            torch.softmax(clean, dim=-1))
    if finite is None:
        return probs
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
    pred, sc = predictions[:, 1:], scores[:, 1:]
    valid = agent_valid[:, 1:].bool()
    T_use = min(num_steps, T_pred)
    # Fast path when everything is finite (one check: a sum is finite iff its terms are,
    # barring overflow, which just takes the exact path).
    all_finite = bool(torch.isfinite(pred.sum() + sc.sum()))
    prob = _mode_probabilities(sc, scores_are_logits, None) if all_finite else \
        mode_probabilities(sc, scores_are_logits)                          # (B, N_A-1, M)
    if guidance == "most_likely":
        prob = torch.zeros_like(prob).scatter_(-1, prob.argmax(dim=-1, keepdim=True), 1.0)
    if all_finite:
        sanitized = torch.zeros(B, dtype=torch.bool, device=pred.device)
        weight = (prob * valid[..., None])[..., None].expand(-1, -1, -1, T_use)
    else:
        point_finite = torch.isfinite(pred).all(-1)                        # (B, N_A-1, M, T)
        sanitized = (~point_finite & valid[..., None, None]).flatten(1).any(1) | \
            (~torch.isfinite(sc) & valid[..., None]).flatten(1).any(1)
        pred = torch.where(point_finite[..., None], pred, torch.zeros_like(pred))
        weight = prob[..., None] * (valid[..., None, None] & point_finite).to(pred.dtype)
        weight = weight[:, :, :, :T_use]
    pos = pred[:, :, :, :T_use].permute(0, 3, 1, 2, 4).reshape(B, T_use, -1, 2)
    w = weight.permute(0, 3, 1, 2).reshape(B, T_use, -1)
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
    to the largest number of live sources of any (sample, step), in their original order
    (occupancy cells first, then the modes)."""
    B, T, _ = plan_xy.shape
    dtype, device = plan_xy.dtype, plan_xy.device
    px, py = plan_xy[..., 0, None], plan_xy[..., 1, None]                      # (B, T, 1)
    parts = []
    sanitized = torch.zeros(B, dtype=torch.bool, device=device)

    def add(x: torch.Tensor, y: torch.Tensor, w: torch.Tensor, reach: float, sigma: float):
        # Only sources within `reach` of the input plan point of the same step count.
        near = (x - px).square_() + (y - py).square_() < reach * reach
        parts.append(torch.stack((x, y, w * near, torch.full_like(w, 0.5 / sigma ** 2)), -1))

    if cfg.use_occupancy and occupancy is not None and occupancy.numel() > 0:
        if occupancy_frames is None:
            raise ValueError("occupancy needs occupancy_frames")
        pos, prob, bad = occupancy_sources(occupancy.to(dtype), occupancy_frames, T, pixels_per_meter,
                                           ego_row, ego_col, cfg.occupancy_top_k, cfg.occupancy_threshold)
        add(pos[..., 0], pos[..., 1], cfg.alpha_occupancy * prob, cfg.d1_occupancy, cfg.sigma_occupancy)
        sanitized |= bad
    if cfg.motion_guidance != "none" and predictions is not None and predictions.shape[1] > 1 \
            and predictions.shape[2] > 0:
        if scores is None or agent_valid is None:
            raise ValueError("predictions need scores and agent_valid")
        pos, prob, bad = motion_sources(predictions.to(dtype), scores.to(dtype), agent_valid, T,
                                        cfg.motion_guidance, cfg.scores_are_logits)
        add(pos[..., 0], pos[..., 1], cfg.alpha_motion * prob, cfg.d2_motion, cfg.sigma_motion)
        sanitized |= bad
    values = torch.cat(parts, 2) if parts else plan_xy.new_zeros(B, T, 0, 4)     # (B,T,N,4)
    # Compact: keep only as many sources per step as the busiest (sample, step) needs, the
    # live ones of each step in their original order (occupancy cells first, then modes).
    live = values[..., 2] > 0
    b, t, k = live.nonzero(as_tuple=True)                        # ordered by (sample, step, k)
    counts = live.sum(-1).flatten()                                                # (B * T,)
    K = int(counts.max()) if counts.numel() else 0
    slot = torch.arange(k.shape[0], device=device) - (torch.cumsum(counts, 0) - counts)[b * T + t]
    out = values.new_zeros(B, T, K, 4)
    out[b, t, slot] = values[b, t, k]
    return FieldSources(out[..., :2], out[..., 2], out[..., 3], sanitized)


class SourceField:
    """The safety field of :class:`FieldSources`, laid out for evaluation: ``sxy (B, 2, T, K)``
    (x row, y row), ``w`` and ``neg_gamma`` (``-1 / (2 sigma^2)``) each ``(B, T, K)``."""

    def __init__(self, sources: FieldSources):
        self.sxy = sources.positions.permute(0, 3, 1, 2).contiguous()
        self.w = sources.weights
        self.neg_gamma = -sources.gamma
        self.neg_2gamma = 2.0 * self.neg_gamma

    def value(self, xy: torch.Tensor):
        """Field ``c (B, T)`` at the points ``xy (B, 2, T)``, plus what :meth:`gradient`
        needs."""
        diff = xy[..., None] - self.sxy                                            # (B,2,T,K)
        # The exponent is floored at -80 (exp(-80) ~ 2e-35, already a zero contribution):
        # far and padded sources would otherwise underflow, and exp's underflow path is
        # several times slower than the whole rest of the field.
        e = torch.exp(((diff * diff).sum(1) * self.neg_gamma).clamp_min(-80.0)) * self.w
        return e.sum(-1), (diff, e)

    def gradient(self, cache) -> torch.Tensor:
        """``dc/dxy (B, 2, T)``: ``-2 gamma e (p - o)`` summed over the sources."""
        diff, e = cache
        return (diff * (self.neg_2gamma * e)[:, None]).sum(-1)

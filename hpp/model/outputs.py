"""Typed values of the network: its output (:class:`HPPOutput`) and what its modules hand each
other inside :meth:`hpp.model.HPP.run` (:class:`SceneContext`, :class:`LevelOutput`,
:class:`OccFormerOutput`), so that no string-keyed dict crosses a module boundary.

Shapes use B samples, N_A agent slots, N_M map polylines, M modes, D = d_model,
T = future_steps, T_occ occupancy frames, H x W the data grid, h x w the decode grid
(``ModelConfig.decode_hw``) and h_l x w_l the grid of occupancy scale l (coarsest first).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass(frozen=True)
class SceneContext:
    """What every reasoning layer (GTFormer's and the Ego Planner's) attends to.

    Attributes:
        q_agent: ``(B, N_A, D)`` agent tokens Q_A of the scene encoder (Mode2Agent keys, and
            the agent side of the eq. 2 fusion).
        agent_valid: ``(B, N_A)`` bool, the slot holds an agent (key mask).
        q_map: ``(B, N_M, D)`` map tokens Q_Map (Mode2Map keys).
        map_valid: ``(B, N_M)`` bool (key mask).
        h_occ: ``(B, D, h, w)`` the joint occupancy features H_occ (Mode2Occ); ``None`` until
            MS-OccFormer has run (level 0 needs none), set with ``dataclasses.replace``.
    """

    q_agent: torch.Tensor
    agent_valid: torch.Tensor
    q_map: torch.Tensor
    map_valid: torch.Tensor
    h_occ: torch.Tensor | None = None


@dataclass(frozen=True)
class LevelOutput:
    """The policies of one GTFormer reasoning level (what the next level, MS-OccFormer and the
    Ego Planner read).

    Attributes:
        query: ``(B, N_A, M, D)`` the level's mode queries Q_{M,k}.
        traj: ``(B, N_A, M, T, 2)`` GMM means [x, y] (ego frame).
        log_sigma: ``(B, N_A, M, T, 2)`` log standard deviations.
        scores: ``(B, N_A, M)`` mode logits.
    """

    query: torch.Tensor
    traj: torch.Tensor
    log_sigma: torch.Tensor
    scores: torch.Tensor


@dataclass(frozen=True)
class OccFormerOutput:
    """What :class:`hpp.model.ms_occformer.MSOccFormer` returns (logits before any sigmoid).

    Attributes:
        q_occ: ``(B, h, w, D)`` the occupancy queries Q_occ (H_occ is built on them).
        joint_logits_decode: ``(B, T_occ, h, w)`` joint occupancy at the decode grid.
        joint_logits: ``(B, T_occ, H, W)`` joint occupancy O (max over the agents that count
            of the upsampled per-agent logits; ``EMPTY_LOGIT`` where none counts).
        agent_logits_decode: ``(B, T_occ, h, w, N_A)`` per-agent occupancy O^A at the decode
            grid (before the trajectory prior; with ``occ_full_resolution`` off, with the prior
            max-pooled to the decode grid, since this is then O^A itself); ``None`` when
            ``occ_agent_conditioned`` is off.
        agent_logits: ``(B, T_occ, H, W, N_A)`` the same upsampled (with the trajectory prior);
            ``None`` as ``agent_logits_decode`` and when ``occ_full_resolution`` is off.
        mask_logits: per scale, coarsest first, ``(B, T_occ, h_l, w_l, N_A)`` logits of the
            blended attention masks M^l; empty when ``occ_attention_mask`` is off.
        mask_head_logits: the same per scale for each scale's own head M^^l (M^^0 = M^0).
        occluded_logits: ``(B, T_occ, H, W)`` occluded-occupancy logits (agents not valid now,
            present at the frame); ``None`` unless ``occ_occluded_head``.
        flow: ``(B, T_occ, H, W, 2)`` backward flow (d_col, d_row) in grid cells (where each
            cell's occupant was ``flow_interval`` steps earlier, Waymo's convention); ``None``
            unless ``occ_flow_head``.
    """

    q_occ: torch.Tensor
    joint_logits_decode: torch.Tensor
    joint_logits: torch.Tensor
    agent_logits_decode: torch.Tensor | None
    agent_logits: torch.Tensor | None
    mask_logits: list[torch.Tensor] = field(default_factory=list)
    mask_head_logits: list[torch.Tensor] = field(default_factory=list)
    occluded_logits: torch.Tensor | None = None
    flow: torch.Tensor | None = None


@dataclass
class HPPOutput:
    """Outputs of :class:`hpp.model.HPP` (all in the ego frame; logits before any sigmoid).

    Shapes use K reasoning levels, B samples, N_A agent slots, M modes, T = future_steps,
    T_occ occupancy frames, H x W the data grid, h_l x w_l the grid of occupancy scale l
    (coarsest first), T_p = plan_steps.

    Attributes:
        trajectories: ``(K, B, N_A, M, T, 2)`` GMM means [x, y] of every level's policy.
        log_sigma: ``(K, B, N_A, M, T, 2)`` log standard deviations [log s_x, log s_y].
        scores: ``(K, B, N_A, M)`` mode logits (softmax over M = p^).
        occ_agent_logits: ``(B, T_occ, H, W, N_A)`` marginal-conditioned (per-agent) occupancy
            O^A of eq. 3, bilinearly upsampled from the decode grid; ``None`` when
            ``occ_agent_conditioned`` or ``occ_full_resolution`` is off (then O^A is
            ``occ_agent_logits_decode``). Padded slots hold arbitrary values.
        occ_joint_logits: ``(B, T_occ, H, W)`` joint occupancy O = max over the agents that count
            (valid, of an occupancy type, the ego only if ``occ_include_ego``); a large negative
            value where no agent counts.
        attention_mask_logits: per occupancy scale, coarsest first, ``(B, T_occ, h_l, w_l, N_A)``
            logits of the learnable attention masks M^l (logit of the blended probability);
            empty when ``occ_attention_mask`` is off.
        mask_head_logits: the same per scale, the logits of each scale's own head
            ``M^^l = sigma(Q^l . MLP_l(H)^T [+ mask prior])`` (``M^^0 = M^0``), what the loss
            supervises by default (``LossConfig.mask_supervision="heads"``); empty when
            ``occ_attention_mask`` is off.
        plan: ``(B, T_p, 3)`` planned ego trajectory [x, y, heading].
        occ_agent_logits_decode: ``(B, T_occ, h, w, N_A)`` O^A logits at the decode grid
            (``None`` when ``occ_agent_conditioned`` is off; see
            :class:`OccFormerOutput` for when they include the prior), for cheaper losses.
        occ_joint_logits_decode: ``(B, T_occ, h, w)`` joint logits at the decode grid.
        occ_occluded_logits: ``(B, T_occ, H, W)`` occluded-occupancy logits (Waymo's "occluded":
            agents not valid now but present at the frame); ``None`` unless
            ``occ_occluded_head``. ``occ_joint_logits`` is the observed occupancy.
        occ_flow: ``(B, T_occ, H, W, 2)`` backward flow (d_col, d_row) in grid cells; ``None``
            unless ``occ_flow_head``.
    """

    trajectories: torch.Tensor
    log_sigma: torch.Tensor
    scores: torch.Tensor
    occ_agent_logits: torch.Tensor | None
    occ_joint_logits: torch.Tensor
    attention_mask_logits: list[torch.Tensor] = field(default_factory=list)
    plan: torch.Tensor | None = None
    occ_agent_logits_decode: torch.Tensor | None = None
    occ_joint_logits_decode: torch.Tensor | None = None
    mask_head_logits: list[torch.Tensor] = field(default_factory=list)
    occ_occluded_logits: torch.Tensor | None = None
    occ_flow: torch.Tensor | None = None

    @property
    def final_trajectories(self) -> torch.Tensor:
        """``(B, N_A, M, T, 2)`` the last level's means."""
        return self.trajectories[-1]

    @property
    def final_scores(self) -> torch.Tensor:
        return self.scores[-1]

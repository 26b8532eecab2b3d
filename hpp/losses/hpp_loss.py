"""The full training objective L = L_occ + L_GT + L_plan (paper Sec. III-F; L_per is absent
with privileged perception).

L_GT = Σ_k (L^k_IL + λ_col · L^k_col) over the K reasoning levels; L_occ on the per-agent
occupancy O^A and on every scale's attention mask (each scale's ground truth is max-pooled to
its resolution); L_plan on the Ego Planner's trajectory. Which agents are supervised: every
valid agent slot for occupancy and for L_IL (the ego too: GTFormer predicts the ego like any
other player, paper Sec. III-D).

The attention-mask term supervises each scale's own mask head M^^l (``mask_supervision="heads"``,
the default; ``output.mask_head_logits``, M^^0 = M^0), in logit space, as Mask2Former and UniAD
supervise each layer's own mask logits. **This differs from the paper**, whose L_occ is on "M",
the blended masks ``M^l = λ Up(M^{l-1}) + (1-λ) M^^l`` the attention uses
(``mask_supervision="blended"`` keeps that reading). Why we changed it:

* The blended target has a floor that penalises correct masks. With λ = 0.5, a right coarse
  mask (1 on the coarse cell that holds the agent) makes ``M^l >= 0.5`` on all of that cell's
  finer cells, occupied or not: for an agent in one of four finer cells the blended Dice is at
  least 1 - 2/(1 + 1 + 3·0.5) = 0.43 even with perfect heads (and on real batches the finer
  scales' blended Dice does stall there).
* Through the blend a head's gradient is scaled by σ'(its logit): without the mask prior
  (``ModelConfig.occ_mask_prior``) the background pushes the finer heads to σ < 1e-4 on every
  cell within a few steps and the gradient on the occupied cells falls to ~1e-7.
* The attention still uses the blended masks, as the paper's eq.; only the supervision moved.

The measurements behind this: ``docs/results/design_measurements.md``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn

from hpp.data.batch import HPPBatch
from hpp.losses.imitation import ImitationLoss
from hpp.losses.interaction import InteractionLoss
from hpp.losses.occupancy import OccupancyLoss
from hpp.losses.plan import PlanLoss


@dataclass(frozen=True)
class LossConfig:
    """Weights of the objective.

    Attributes:
        occupancy_weight: weight of L_occ on O^A.
        mask_weight: weight of L_occ on the attention masks (per scale, summed; which masks: see
            ``mask_supervision``).
        dice_weight: λ_Dice inside L_occ (paper: 5).
        topk_ratio: top-k fraction of the BCE (official code: 0.25).
        imitation_weight: weight of Σ_k L^k_IL.
        score_weight: cross-entropy weight inside L_IL.
        collision_weight: λ_col (Table 11 row 1 sets it to 0).
        collision_distance: d_col in metres.
        plan_weight: weight of L_plan.
        plan_heading_weight: weight of the plan's heading term (our addition, see
            :mod:`hpp.losses.plan`).
        log_sigma_min, log_sigma_max: clamp of log σ in the NLL.
        mask_supervision: ``"heads"`` (default) supervises each scale's own mask head M^^l,
            ``"blended"`` (the paper) the blended masks M^l the attention uses (see the module
            doc for why the default differs).
    """
    occupancy_weight: float = 1.0
    mask_weight: float = 1.0
    dice_weight: float = 5.0
    topk_ratio: float = 0.25
    imitation_weight: float = 1.0
    score_weight: float = 1.0
    collision_weight: float = 1.0
    collision_distance: float = 3.0
    plan_weight: float = 1.0
    plan_heading_weight: float = 0.5
    log_sigma_min: float = -2.0
    log_sigma_max: float = 2.0
    mask_supervision: str = "heads"

    def __post_init__(self) -> None:
        if self.mask_supervision not in ("heads", "blended"):
            raise ValueError(f"mask_supervision must be 'heads' or 'blended', got "
                             f"{self.mask_supervision!r}")


class HPPLoss(nn.Module):
    """Computes every term from an ``HPPOutput`` and the batch; returns a dict of scalars
    with the total under ``"loss"``.

    Args:
        cfg: the weights.
        occupancy_frames: the data's ``occupancy_frames`` (1-based future steps). When given, an
            agent's occupancy (O^A and the masks) is not supervised at a frame where its state is
            unknown (``agent_future_valid`` False): the raster cannot draw an unknown state, so
            the target there says "absent" where the truth is "not recorded". ``None``: every
            frame of a valid agent counts.
    """

    def __init__(self, cfg: LossConfig = LossConfig(),
                 occupancy_frames: Sequence[int] | None = None):
        super().__init__()
        self.cfg = cfg
        self.occupancy_frames = None if occupancy_frames is None else tuple(int(f) for f in occupancy_frames)
        # Their 0-based future-step indices, kept on the module's device (no copy per step).
        self.register_buffer("occupancy_steps", None if occupancy_frames is None else
                             torch.tensor(self.occupancy_frames) - 1, persistent=False)
        self.occupancy = OccupancyLoss(cfg.dice_weight, cfg.topk_ratio)
        self.imitation = ImitationLoss(cfg.score_weight, cfg.log_sigma_min, cfg.log_sigma_max)
        self.interaction = InteractionLoss(cfg.collision_distance)
        self.plan = PlanLoss(cfg.plan_heading_weight)

    def forward(self, output, batch: HPPBatch, stage: str = "end_to_end") -> dict[str, torch.Tensor]:
        """``stage="warmup"`` keeps only the scene-understanding terms (occupancy and level-0
        imitation), the first stage of the paper's two-stage schedule."""
        cfg = self.cfg
        agent_mask = batch.agent_valid
        steps = output.trajectories.shape[-2]
        target = batch.agent_future[:, :, :steps, :2]
        target_valid = batch.agent_future_valid[:, :, :steps]
        terms: dict[str, torch.Tensor] = {}
        levels = output.trajectories.shape[0] if stage == "end_to_end" else 1
        imitation = []
        interaction = []
        for level in range(levels):
            imitation.append(self.imitation(output.trajectories[level], output.log_sigma[level],
                                            output.scores[level], target, target_valid, agent_mask))
            if level > 0 and cfg.collision_weight > 0:
                interaction.append(self.interaction(output.trajectories[level], output.trajectories[level - 1],
                                                    agent_mask))
        terms["imitation"] = torch.stack(imitation).sum()
        terms["interaction"] = torch.stack(interaction).sum() if interaction else terms["imitation"] * 0.0
        occ_mask = self._occupancy_mask(batch)                                          # (B, T_occ, N_A)
        if output.occ_agent_logits is not None:
            terms["occupancy"] = self.occupancy(output.occ_agent_logits, batch.occ_agents, occ_mask)
        else:  # ablation without agent-conditioned occupancy (Table 9 row 3): supervise the joint map
            joint_target = (batch.occ_agents & agent_mask[:, None, None, None, :]).any(-1, keepdim=True)
            any_agent = agent_mask.any(-1, keepdim=True)
            terms["occupancy"] = self.occupancy(output.occ_joint_logits[..., None], joint_target, any_agent)
        mask_logits = output.mask_head_logits if cfg.mask_supervision == "heads" else output.attention_mask_logits
        masks = [self.occupancy(logits, batch.occ_agents, occ_mask) for logits in mask_logits]
        terms["attention_mask"] = torch.stack(masks).sum() if masks else terms["occupancy"] * 0.0
        plan_steps = output.plan.shape[1]
        if stage == "end_to_end":
            terms["plan"] = self.plan(output.plan, batch.agent_future[:, 0, :plan_steps, :3],
                                      batch.agent_future_valid[:, 0, :plan_steps])
        else:
            terms["plan"] = output.plan.sum() * 0.0
        terms["loss"] = (cfg.imitation_weight * terms["imitation"] + cfg.collision_weight * terms["interaction"]
                         + cfg.occupancy_weight * terms["occupancy"] + cfg.mask_weight * terms["attention_mask"]
                         + cfg.plan_weight * terms["plan"])
        if stage != "end_to_end":
            # Keep every head in the graph with zero weight, so DDP sees no unused parameters.
            terms["loss"] = terms["loss"] + 0.0 * (output.trajectories.sum() + output.log_sigma.sum()
                                                   + output.scores.sum())
        return terms

    def _occupancy_mask(self, batch: HPPBatch) -> torch.Tensor:
        """``(B, T_occ, N_A)`` which per-agent occupancy frames are supervised."""
        agent_mask = batch.agent_valid
        frames = batch.occ_agents.shape[1]
        if self.occupancy_frames is None:
            return agent_mask[:, None, :].expand(-1, frames, -1)
        horizon = batch.agent_future_valid.shape[-1]
        if len(self.occupancy_frames) != frames or max(self.occupancy_frames) > horizon \
                or min(self.occupancy_frames) < 1:
            raise ValueError(f"occupancy_frames {self.occupancy_frames} do not fit the batch: "
                             f"{frames} occupancy frames, future steps 1..{horizon}")
        known = batch.agent_future_valid.index_select(2, self.occupancy_steps).transpose(1, 2)  # (B, T_occ, N_A)
        return agent_mask[:, None, :] & known

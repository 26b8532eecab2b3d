"""Each loss term against a hand computation, with masked steps and padded agents."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from hpp.losses.hpp_loss import HPPLoss
from hpp.losses.imitation import ImitationLoss, positive_mode
from hpp.losses.interaction import InteractionLoss
from hpp.losses.occupancy import OccupancyLoss, PooledOccupancy, dice_loss, downsample_occupancy, topk_bce
from hpp.losses.plan import PlanLoss


def _bce(logit: float, y: float) -> float:
    p = 1 / (1 + math.exp(-logit))
    return -(y * math.log(p) + (1 - y) * math.log(1 - p))


def test_topk_bce_keeps_the_largest_quarter():
    logits = torch.tensor([[2.0, -1.0, 0.0, 3.0]])
    target = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    losses = sorted([_bce(2, 0), _bce(-1, 0), _bce(0, 1), _bce(3, 1)], reverse=True)
    # 4 pixels * 0.25 = 1 pixel kept: the largest loss, BCE(2, 0).
    assert math.isclose(topk_bce(logits, target, torch.tensor([True]), 0.25).item(), losses[0], rel_tol=1e-6)
    assert math.isclose(topk_bce(logits, target, torch.tensor([True]), 0.5).item(), sum(losses[:2]) / 2, rel_tol=1e-6)


def test_dice_hand_case_and_invalid_masks_ignored():
    logits = torch.tensor([[0.0, 0.0], [50.0, -50.0]])
    target = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    # Row 0: p = (0.5, 0.5): 1 - (2*0.5 + 1) / (1 + 1 + 1) = 1/3. Row 1 is perfect: ~0.
    assert math.isclose(dice_loss(logits, target, torch.tensor([True, False])).item(), 1 / 3, rel_tol=1e-6)
    assert math.isclose(dice_loss(logits, target, torch.tensor([True, True])).item(), 1 / 6, rel_tol=1e-5)


def test_occupancy_loss_ignores_padded_agents_and_pools_targets():
    torch.manual_seed(0)
    logits = torch.randn(1, 2, 4, 4, 3)
    target = torch.zeros(1, 2, 8, 8, 3, dtype=torch.bool)
    target[0, 0, 0:2, 0:2, 0] = True
    valid = torch.tensor([[True, True, False]])
    loss = OccupancyLoss()(logits, target, valid)
    changed = logits.clone()
    changed[..., 2] = 100.0  # the padded agent's logits must not matter
    assert torch.allclose(loss, OccupancyLoss()(changed, target, valid))
    pooled = downsample_occupancy(target, (4, 4))
    assert pooled[0, 0, 0, 0, 0] == 1 and pooled.sum() == 1
    expected = OccupancyLoss()(logits, pooled, valid)
    assert torch.allclose(loss, expected)


def test_imitation_loss_hand_case_with_masked_step():
    # One agent, two modes, two steps; the second step is invalid, so the positive mode is
    # chosen at step 0: mode 1 (distance 0) beats mode 0 (distance 1).
    traj = torch.tensor([[[[[1.0, 0.0], [9.0, 9.0]], [[0.0, 0.0], [50.0, 50.0]]]]])
    log_sigma = torch.zeros_like(traj)
    log_sigma[..., 1, :, :] = math.log(2.0)
    scores = torch.tensor([[[0.0, 0.0]]])
    target = torch.zeros(1, 1, 2, 2)
    valid = torch.tensor([[[True, False]]])
    assert positive_mode(traj, target, valid).item() == 1
    loss = ImitationLoss()(traj, log_sigma, scores, target, valid, torch.tensor([[True]]))
    nll = 2 * math.log(2.0) + 0.0  # log σx + log σy, Δ = 0
    assert math.isclose(loss.item(), nll + math.log(2.0), rel_tol=1e-6)  # + CE of uniform over 2


def test_imitation_loss_padded_agent_has_no_influence():
    torch.manual_seed(1)
    traj = torch.randn(2, 3, 4, 5, 2)
    log_sigma = torch.randn_like(traj) * 0.1
    scores = torch.randn(2, 3, 4)
    target = torch.randn(2, 3, 5, 2)
    valid = torch.ones(2, 3, 5, dtype=torch.bool)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    loss = ImitationLoss()(traj, log_sigma, scores, target, valid, mask)
    traj2 = traj.clone()
    traj2[0, 2] += 100
    traj2[1, 1:] -= 50
    assert torch.allclose(loss, ImitationLoss()(traj2, log_sigma, scores, target, valid, mask))


def test_interaction_loss_hand_case():
    # Agent 0 at (0,0) and agent 1's previous level at (1,0): D = 1 < 3 -> 1 / (1 + 1) = 0.5.
    current = torch.zeros(1, 3, 1, 1, 2)
    current[0, 1, 0, 0] = torch.tensor([10.0, 0.0])
    current[0, 2, 0, 0] = torch.tensor([0.5, 0.0])  # padded agent: ignored on both sides
    previous = current.clone()
    previous[0, 1, 0, 0] = torch.tensor([1.0, 0.0])
    mask = torch.tensor([[True, True, False]])
    loss = InteractionLoss(collision_distance=3.0)(current, previous, mask)
    # Agent 0: 0.5 (against 1 at distance 1). Agent 1 (at 10, 0): far from 0's previous (0, 0): 0.
    assert math.isclose(loss.item(), 0.25, rel_tol=1e-6)


def test_plan_loss_masked_mean_distance():
    plan = torch.tensor([[[3.0, 4.0], [0.0, 0.0], [1.0, 0.0]]])
    target = torch.zeros(1, 3, 2)
    valid = torch.tensor([[True, False, True]])
    assert math.isclose(PlanLoss()(plan, target, valid).item(), (5 + 1) / 2)


def test_plan_heading_term():
    plan = torch.tensor([[[0.0, 0.0, math.pi / 2]]])
    target = torch.zeros(1, 1, 3)
    valid = torch.tensor([[True]])
    assert math.isclose(PlanLoss(heading_weight=2.0)(plan, target, valid).item(), 2.0, rel_tol=1e-6)
    assert PlanLoss()(plan, target, valid).item() == 0.0


def test_occupancy_loss_per_frame_mask_drops_exactly_those_masks():
    torch.manual_seed(1)
    logits = torch.randn(1, 2, 4, 4, 2)
    target = torch.zeros(1, 2, 4, 4, 2, dtype=torch.bool)
    target[0, :, 1, 1, :] = True
    frame_valid = torch.tensor([[[True, True], [True, False]]])  # agent 1 unknown at frame 1
    loss = OccupancyLoss()(logits, target, frame_valid)
    changed = logits.clone()
    changed[0, 1, :, :, 1] = 100.0  # the dropped mask
    assert torch.allclose(loss, OccupancyLoss()(changed, target, frame_valid))
    rows = [(0, 0), (0, 1), (1, 0)]  # (frame, agent) kept
    flat_logits = torch.stack([logits[0, f, :, :, a].flatten() for f, a in rows])
    flat_target = torch.stack([target[0, f, :, :, a].flatten() for f, a in rows])
    keep = torch.ones(3, dtype=torch.bool)
    expected = topk_bce(flat_logits, flat_target, keep, 0.25) + 5.0 * dice_loss(flat_logits, flat_target, keep)
    assert torch.allclose(loss, expected)


def test_hpp_loss_skips_occupancy_frames_whose_state_is_unknown():
    future_valid = torch.ones(1, 3, 6, dtype=torch.bool)
    future_valid[0, 1, 3] = False  # agent 1 unknown at future step 4 (frame 1)
    batch = SimpleNamespace(
        agent_valid=torch.tensor([[True, True, False]]),
        agent_future_valid=future_valid,
        occ_agents=torch.zeros(1, 3, 4, 4, 3, dtype=torch.bool),
    )
    mask = HPPLoss(occupancy_frames=(2, 4, 6))._occupancy_mask(batch)
    expected = torch.tensor([[[True, True, False], [True, False, False], [True, True, False]]])
    assert torch.equal(mask, expected)
    assert torch.equal(HPPLoss()._occupancy_mask(batch), batch.agent_valid[:, None].expand(1, 3, 3))
    with pytest.raises(ValueError, match="do not fit"):
        HPPLoss(occupancy_frames=(2, 4, 8))._occupancy_mask(batch)


def test_pooled_targets_equal_max_pooling_at_every_resolution():
    g = torch.Generator().manual_seed(2)
    target = torch.rand(2, 3, 16, 16, 4, generator=g) > 0.97
    pooled = PooledOccupancy(target)
    for size in ((8, 8), (2, 2), (4, 4), (16, 16), (1, 1)):
        got = pooled.at(size)
        assert got.dtype == torch.bool
        assert torch.equal(got.float(), downsample_occupancy(target, size).float()), size
    with pytest.raises(ValueError, match="cannot be pooled"):
        pooled.at((5, 5))


def _all_pairs_interaction(current, previous, agent_mask, d_col=3.0):
    """The definition: every mode of i against every mode of every other j, max of the penalty."""
    agents = current.shape[1]
    previous = previous.detach()
    dist = (current[:, :, :, :, None, None, :] - previous.permute(0, 3, 1, 2, 4)[:, None, None]).norm(dim=-1)
    other = agent_mask[:, None, :] & ~torch.eye(agents, dtype=torch.bool)[None]
    close = (dist < d_col) & other[:, :, None, None, :, None]
    worst = torch.where(close, 1.0 / (1.0 + dist), torch.zeros_like(dist)).flatten(-2).amax(dim=-1)
    weight = agent_mask[:, :, None, None].expand_as(worst)
    return (worst * weight).sum() / weight.sum().clamp(min=1)


def test_interaction_loss_equals_its_all_pairs_definition_with_its_gradient():
    g = torch.Generator().manual_seed(3)
    for _ in range(3):
        current = (torch.randn(3, 7, 4, 9, 2, generator=g) * 4).requires_grad_()
        previous = torch.randn(3, 7, 4, 9, 2, generator=g) * 4
        mask = torch.rand(3, 7, generator=g) > 0.3
        mask[0] = False
        mask[0, 0] = True  # a sample with one agent
        ours = InteractionLoss()(current, previous, mask)
        reference = _all_pairs_interaction(current, previous, mask)
        torch.testing.assert_close(ours, reference)
        assert float(ours.detach()) > 0
        torch.testing.assert_close(torch.autograd.grad(ours, current)[0], torch.autograd.grad(reference, current)[0])

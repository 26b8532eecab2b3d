"""The Waymo occupancy-flow loss terms (hpp.losses.flow) and where they must give no gradient."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from hpp.config import get_data_config
from hpp.losses.flow import flow_l1, flow_trace_xe, occupancy_xe, warp_by_flow
from hpp.losses.hpp_loss import HPPLoss, LossConfig
from hpp.metrics.occupancy_flow import flow_warp_torch
from hpp.model import HPP, get_model_config
from hpp.model.ms_occformer import EMPTY_LOGIT
from tests.helpers.model import real_batch

FLOW_TERMS = ("observed_xe", "occluded_xe", "flow", "flow_trace")


def test_warp_by_flow_is_the_metric_warp():
    g = torch.Generator().manual_seed(0)
    origin = (torch.rand(2, 3, 17, 13, generator=g) > 0.6).float()
    for scale in (0.3, 3.0, 20.0):
        flow = torch.randn(2, 3, 17, 13, 2, generator=g) * scale
        torch.testing.assert_close(
            warp_by_flow(origin, flow), flow_warp_torch(origin, flow).float(), rtol=1e-5, atol=1e-5
        )


def test_flow_l1_counts_only_cells_with_true_flow():
    true = torch.zeros(1, 2, 2, 2, 2)
    true[0, 0, 0, 0] = torch.tensor([2.0, -1.0])
    true[0, 1, 1, 1] = torch.tensor([0.0, 4.0])
    pred = torch.full_like(true, 1.0)  # everywhere (1, 1)
    # Frame 0: |1-2| + |1+1| = 3 over 1 cell; frame 1: |1| + |1-4| = 4 over 1 cell; mean 3.5.
    valid = torch.ones(1, 2, dtype=torch.bool)
    assert math.isclose(float(flow_l1(pred, true, valid)), 3.5, rel_tol=1e-6)
    assert math.isclose(float(flow_l1(pred, true, torch.tensor([[False, True]]))), 4.0, rel_tol=1e-6)
    # Nothing moving: zero, still in the graph.
    pred.requires_grad_()
    empty = flow_l1(pred, torch.zeros_like(true), valid)
    assert float(empty.detach()) == 0.0 and empty.requires_grad


def test_occupancy_xe_is_the_mean_cross_entropy_of_the_frames_that_count():
    logits = torch.tensor([[[[0.0, 2.0]], [[-1.0, 1.0]]]])  # (1, 2, 1, 2)
    target = torch.tensor([[[[True, False]], [[False, False]]]])

    def bce(x, y):
        p = 1 / (1 + math.exp(-x))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    frame0 = (bce(0.0, 1) + bce(2.0, 0)) / 2
    frame1 = (bce(-1.0, 0) + bce(1.0, 0)) / 2
    assert math.isclose(
        float(occupancy_xe(logits, target, torch.tensor([[True, True]]))), (frame0 + frame1) / 2, rel_tol=1e-6
    )
    assert math.isclose(float(occupancy_xe(logits, target, torch.tensor([[True, False]]))), frame0, rel_tol=1e-6)


def test_flow_trace_is_the_bce_of_the_warped_origin_times_the_predicted_occupancy():
    g = torch.Generator().manual_seed(1)
    obs, occl = torch.randn(1, 2, 6, 5, generator=g), torch.randn(1, 2, 6, 5, generator=g)
    flow = (torch.randn(1, 2, 6, 5, 2, generator=g) * 2).requires_grad_()
    origin = torch.rand(1, 2, 6, 5, generator=g) > 0.5
    true_obs, true_occ = torch.rand(1, 2, 6, 5, generator=g) > 0.7, torch.rand(1, 2, 6, 5, generator=g) > 0.9
    valid = torch.ones(1, 2, dtype=torch.bool)
    loss = flow_trace_xe(obs, occl, flow, origin, true_obs, true_occ, valid)
    pred = (obs.sigmoid() + occl.sigmoid()).clamp(0, 1) * flow_warp_torch(origin, flow.detach()).float()
    pred = pred.clamp(1e-7, 1 - 1e-7)
    target = (true_obs | true_occ).float()
    expected = -(target * pred.log() + (1 - target) * (1 - pred).log()).mean()
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    (grad,) = torch.autograd.grad(loss, flow)
    assert grad.abs().sum() > 0  # the warp passes a gradient


def _model_and_output(shared_data, **changes):
    """An untrained tiny model with the heads on a real batch (sample 0 has padded slots), and
    its output with leaf tensors for the loss's inputs."""
    dc = get_data_config("tiny")
    torch.manual_seed(0)
    model = HPP(get_model_config("tiny", dc, occ_flow_head=True, occ_occluded_head=True, **changes)).eval()
    batch = real_batch(shared_data, dc, 2, 0)
    with torch.no_grad():
        out = model(batch)
    leaves = {
        name: getattr(out, name).detach().clone().requires_grad_()
        for name in ("occ_joint_logits", "occ_occluded_logits", "occ_flow", "occ_agent_logits_decode")
    }
    return dc, batch, replace(out, **leaves), leaves


@pytest.mark.parametrize("full_resolution", [True, False])
def test_heads_add_the_occupancy_flow_terms(shared_data, full_resolution):
    dc, batch, out, _ = _model_and_output(shared_data, occ_full_resolution=full_resolution)
    terms = HPPLoss(occupancy_frames=dc.occupancy_frames)(out, batch)
    assert set(FLOW_TERMS) <= set(terms)
    assert all(torch.isfinite(terms[k]) and float(terms[k].detach()) > 0 for k in FLOW_TERMS)
    cfg = LossConfig()
    rest = sum(
        getattr(cfg, w) * terms[k]
        for k, w in (
            ("imitation", "imitation_weight"),
            ("interaction", "collision_weight"),
            ("occupancy", "occupancy_weight"),
            ("attention_mask", "mask_weight"),
            ("plan", "plan_weight"),
        )
    )
    flows = sum(
        getattr(cfg, w) * terms[k]
        for k, w in zip(FLOW_TERMS, ("observed_weight", "occluded_weight", "flow_weight", "flow_trace_weight"))
    )
    torch.testing.assert_close(terms["loss"], rest + flows)
    # Zero weights: no term at all.
    off = HPPLoss(
        LossConfig(observed_weight=0, occluded_weight=0, flow_weight=0, flow_trace_weight=0),
        occupancy_frames=dc.occupancy_frames,
    )(out, batch)
    assert not set(FLOW_TERMS) & set(off)
    torch.testing.assert_close(off["loss"], rest)
    # No heads: no term, as before.
    plain = replace(out, occ_flow=None, occ_occluded_logits=None)
    assert not set(FLOW_TERMS) & set(HPPLoss(occupancy_frames=dc.occupancy_frames)(plain, batch))


def test_unknown_frames_and_padded_agents_get_no_gradient(shared_data):
    """A frame no agent slot has a state at is past the log (drawn empty): none of the four
    terms sees it, nor, for the flow terms, the next frame, whose origin it is. Padded agent
    slots get no gradient on their decode-grid O^A."""
    dc, batch, out, leaves = _model_and_output(shared_data, occ_full_resolution=False)
    step = dc.occupancy_frames[1] - 1
    batch.agent_future_valid[0, :, step] = False  # sample 0, frame 1
    terms = HPPLoss(occupancy_frames=dc.occupancy_frames)(out, batch)
    for name, leaf in (
        ("observed_xe", "occ_joint_logits"),
        ("occluded_xe", "occ_occluded_logits"),
        ("flow_trace", "occ_joint_logits"),
        ("flow_trace", "occ_occluded_logits"),
        ("flow", "occ_flow"),
        ("flow_trace", "occ_flow"),
    ):
        (grad,) = torch.autograd.grad(terms[name], leaves[leaf], retain_graph=True)
        assert not grad[0, 1].any(), (name, leaf)
        assert grad[1, 1].any(), (name, leaf)  # the other sample's frame 1 counts
        if name in ("flow", "flow_trace"):
            assert not grad[0, 2].any(), (name, leaf)  # its origin (frame 1) is unknown
    padded = ~batch.agent_valid
    assert padded.any()
    (grad,) = torch.autograd.grad(terms["loss"], leaves["occ_agent_logits_decode"], retain_graph=True)
    assert not grad.permute(0, 4, 1, 2, 3)[padded].any()
    assert grad.permute(0, 4, 1, 2, 3)[batch.agent_valid].any()


def test_a_sample_without_a_counted_agent_has_no_observed_term(shared_data):
    dc, batch, out, leaves = _model_and_output(shared_data)
    with torch.no_grad():
        leaves["occ_joint_logits"][0] = EMPTY_LOGIT
    terms = HPPLoss(occupancy_frames=dc.occupancy_frames)(out, batch)
    assert float(terms["observed_xe"].detach()) < 1.0  # not ~1e4 * (occupied fraction)
    (grad,) = torch.autograd.grad(terms["observed_xe"], leaves["occ_joint_logits"])
    assert not grad[0].any() and grad[1].any()

"""Tests of the HPP network on real WOMD batches (``conftest.make_batch``) with the paper's losses."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from hpp.config import get_data_config
from hpp.losses.hpp_loss import HPPLoss, LossConfig
from hpp.model import ABLATIONS, HPP, MODEL_INPUTS, NETWORK_SWITCHES, HPPExportable, HPPOutput, get_model_config
from hpp.model.config import NUM_AGENT_TYPES, bev_in_channels
from tests.helpers.model import shared_state

torch.set_num_threads(2)


def build(name="tiny", seed=0, data_cfg=None, **overrides):
    dc = get_data_config(name) if data_cfg is None else data_cfg
    cfg = get_model_config(name, dc, **overrides)
    torch.manual_seed(seed)
    return HPP(cfg), dc


def check_shapes(out: HPPOutput, cfg, b: int):
    K, N, M, T = cfg.num_levels, cfg.num_agents, cfg.num_modes, cfg.future_steps
    To, H, W = cfg.num_occ_frames, cfg.grid_height, cfg.grid_width
    assert out.trajectories.shape == (K, b, N, M, T, 2)
    assert out.log_sigma.shape == (K, b, N, M, T, 2)
    assert out.scores.shape == (K, b, N, M)
    assert out.occ_agent_logits.shape == (b, To, H, W, N)
    assert out.occ_joint_logits.shape == (b, To, H, W)
    assert len(out.attention_mask_logits) == cfg.occ_scales
    for level, m in enumerate(out.attention_mask_logits):
        assert m.shape == (b, To, *cfg.scale_hw(level), N)
    assert out.plan.shape == (b, cfg.plan_steps, 3)
    for name in ("trajectories", "log_sigma", "scores", "occ_agent_logits", "occ_joint_logits", "plan"):
        assert torch.isfinite(getattr(out, name)).all(), name
    assert out.occ_joint_logits.min() >= -1.0e4
    for m in out.attention_mask_logits:
        assert torch.isfinite(m).all() and m.abs().max() <= 14.0  # logit(1e-6) ~ 13.8


def test_tiny_shapes_and_ranges(make_batch):
    model, dc = build()
    batch = make_batch(dc, 3, 0)
    assert batch.bev_raster.shape[1] == model.cfg.in_channels == bev_in_channels(dc)
    out = model.eval()(batch)
    check_shapes(out, model.cfg, 3)
    # Trajectories start near the agents' current positions (offset decoder).
    assert out.trajectories.abs().max() < 1e3


def test_modules_hand_each_other_typed_values(make_batch):
    """MS-OccFormer returns an OccFormerOutput, every GTFormer level a LevelOutput, and the
    reasoning layers get a frozen SceneContext (H_occ only after MS-OccFormer); the network's
    output is assembled from them."""
    from hpp.model.outputs import LevelOutput, OccFormerOutput, SceneContext

    model, dc = build()
    batch = make_batch(dc, 2, 0)
    seen = {"levels": [], "contexts": []}
    level = model.gtformer.level

    def spy(k, q, ctx, base, prev=None):
        seen["contexts"].append(ctx)
        out = level(k, q, ctx, base, prev)
        seen["levels"].append(out)
        return out

    model.gtformer.level = spy
    model.occformer.register_forward_hook(lambda module, args, out: seen.setdefault("occ", out))
    with torch.no_grad():
        out = model.eval()(batch)
    assert isinstance(seen["occ"], OccFormerOutput)
    assert all(isinstance(lv, LevelOutput) for lv in seen["levels"]) and len(seen["levels"]) == model.cfg.num_levels
    ctx0, *later = seen["contexts"]
    assert later  # the tiny preset has levels after MS-OccFormer
    assert isinstance(ctx0, SceneContext) and ctx0.h_occ is None
    assert all(c.h_occ is not None and c.h_occ.shape == (2, model.cfg.d_model, *model.cfg.decode_hw) for c in later)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx0.h_occ = later[0].h_occ
    assert torch.equal(out.trajectories, torch.stack([lv.traj for lv in seen["levels"]]))
    assert out.occ_joint_logits is seen["occ"].joint_logits


@pytest.mark.parametrize("name", ["womd_planning", "womd_occflow", "nuscenes", "carla"])
def test_big_preset_shapes(make_batch, name):
    model, dc = build(name)
    cfg = model.cfg
    assert (
        cfg.d_model,
        cfg.num_heads,
        cfg.dropout,
        cfg.num_modes,
        cfg.num_levels,
        cfg.occ_scales,
        cfg.planner_layers,
    ) == (256, 8, 0.1, 6, 3, 3, 3)
    with torch.inference_mode():
        out = model.eval()(make_batch(dc, 1, 0))
    check_shapes(out, cfg, 1)


def test_wrong_bev_channels_raises(make_batch):
    model, dc = build()
    batch = make_batch(dc, 1, 0)
    batch.bev_raster = batch.bev_raster[:, :-1]
    with pytest.raises(ValueError, match="channels"):
        model(batch)


def _valid_views(out: HPPOutput, valid: torch.Tensor):
    """Outputs restricted to valid agent slots (flattened), plus agent-independent outputs."""
    sel = valid
    return {
        "traj": out.trajectories[:, sel],
        "sigma": out.log_sigma[:, sel],
        "scores": out.scores[:, sel],
        "occ_agent": out.occ_agent_logits.permute(0, 4, 1, 2, 3)[sel],
        "masks": [m.permute(0, 4, 1, 2, 3)[sel] for m in out.attention_mask_logits],
        "joint": out.occ_joint_logits,
        "plan": out.plan,
    }


def _assert_close(a, b, atol=1e-5):
    if isinstance(a, list):
        for x, y in zip(a, b):
            _assert_close(x, y, atol)
        return
    torch.testing.assert_close(a, b, atol=atol, rtol=1e-5)


def test_padding_has_no_influence(make_batch):
    # 96 polylines so that the second (real) scene has padded polylines too.
    model, dc = build(data_cfg=get_data_config("tiny").with_(num_map_polylines=96))
    model.eval()
    batch = make_batch(dc, 2, 1)
    assert (~batch.agent_valid).any() and (~batch.map_valid).any()
    g = torch.Generator().manual_seed(5)
    noisy = dataclasses.replace(batch)
    av = batch.agent_valid
    hv = batch.agent_history_valid & av[..., None]
    noise = torch.randn(batch.agent_history.shape, generator=g) * 20
    noisy.agent_history = torch.where(hv[..., None], batch.agent_history, noise)
    noisy.agent_type = torch.where(av, batch.agent_type, torch.randint(0, NUM_AGENT_TYPES, av.shape, generator=g))
    mv = batch.map_valid
    pv = batch.map_point_valid & mv[..., None]
    noisy.map_points = torch.where(
        pv[..., None], batch.map_points, torch.randn(batch.map_points.shape, generator=g) * 30
    )
    noisy.map_type = torch.where(mv, batch.map_type, torch.randint(0, 10, mv.shape, generator=g))
    noisy.map_traffic_light = torch.where(mv, batch.map_traffic_light, torch.randint(0, 4, mv.shape, generator=g))
    noisy.map_speed_limit = torch.where(mv, batch.map_speed_limit, torch.rand(mv.shape, generator=g) * 30)
    rv = batch.route_valid
    noisy.route = torch.where(rv[..., None], batch.route, torch.randn(batch.route.shape, generator=g) * 10)
    with torch.no_grad():
        a = _valid_views(model(batch), av)
        b = _valid_views(model(noisy), av)
    for k in a:
        _assert_close(a[k], b[k])


def test_agent_permutation_equivariance(make_batch):
    model, dc = build()
    model.eval()
    batch = make_batch(dc, 2, 2)
    n = dc.num_agents
    perm = torch.cat(
        (torch.zeros(1, dtype=torch.long), torch.randperm(n - 1, generator=torch.Generator().manual_seed(3)) + 1)
    )
    permuted = dataclasses.replace(batch)
    for name in ("agent_history", "agent_history_valid", "agent_valid", "agent_type"):
        setattr(permuted, name, getattr(batch, name)[:, perm])
    with torch.no_grad():
        a = model(batch)
        b = model(permuted)
    _assert_close(a.trajectories[:, :, perm], b.trajectories, 1e-4)
    _assert_close(a.scores[:, :, perm], b.scores, 1e-4)
    _assert_close(a.occ_agent_logits[..., perm], b.occ_agent_logits, 1e-4)
    _assert_close(a.occ_joint_logits, b.occ_joint_logits, 1e-4)
    for x, y in zip(a.attention_mask_logits, b.attention_mask_logits):
        valid = batch.agent_valid[:, perm]
        _assert_close(x[..., perm].permute(0, 4, 1, 2, 3)[valid], y.permute(0, 4, 1, 2, 3)[valid], 1e-4)
    _assert_close(a.plan, b.plan, 1e-4)


def test_mask_heads_are_what_the_blended_masks_are_made_of_and_what_the_loss_supervises(make_batch):
    # M^l = lambda Up(M^{l-1}) + (1 - lambda) sigma(head_l); M^0 is its own head. The loss supervises
    # the heads (default) or, with mask_supervision="blended", the blended masks (hpp.losses.hpp_loss).
    model, dc = build()
    batch = make_batch(dc, 2, 0)
    with torch.no_grad():
        out = model.eval()(batch)
    blended, heads = out.attention_mask_logits, out.mask_head_logits
    assert len(heads) == len(blended) == model.cfg.occ_scales
    assert torch.equal(heads[0], blended[0])
    lam = model.cfg.mask_lambda
    for level in range(1, len(heads)):
        assert heads[level].shape == blended[level].shape
        b, t, h, w, n = heads[level].shape
        coarse = torch.sigmoid(blended[level - 1]).flatten(0, 1).permute(0, 3, 1, 2)
        up = F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False)
        up = up.permute(0, 2, 3, 1).reshape(b, t, h, w, n)
        expected = (lam * up + (1 - lam) * torch.sigmoid(heads[level])).clamp(1e-6, 1 - 1e-6)
        torch.testing.assert_close(torch.sigmoid(blended[level]), expected, atol=1e-5, rtol=1e-4)
    criterion = HPPLoss(LossConfig(mask_supervision="blended"))
    literal = criterion(out, batch)["attention_mask"]
    expected = sum(criterion.occupancy(m, batch.occ_agents, batch.agent_valid) for m in blended)
    torch.testing.assert_close(literal, expected)
    assert HPPLoss().cfg.mask_supervision == "heads"
    on_heads = HPPLoss()(out, batch)["attention_mask"]
    expected = sum(criterion.occupancy(m, batch.occ_agents, batch.agent_valid) for m in heads)
    torch.testing.assert_close(on_heads, expected)
    assert not torch.allclose(literal, on_heads)


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"occ_flow_head": True, "occ_occluded_head": True},
        {"occ_flow_head": True, "occ_occluded_head": True, "occ_full_resolution": False},
    ],
)
def test_every_parameter_gets_gradient(make_batch, changes):
    model, dc = build(**changes)
    model.train()
    batch = make_batch(dc, 2, 3)
    # These scenes have no red light on the route: add one stop line so that input branch runs.
    batch.route_stop_valid[1] = True
    batch.route_stop_s[1] = 12.0
    loss = HPPLoss()(model(batch), batch)["loss"]
    loss.backward()
    # The last bias of a score head is shared by all M modes and the scores only enter through a
    # softmax, which is invariant to it: its gradient is zero up to rounding.
    invariant = {
        n
        for n, _ in model.named_parameters()
        if ".score.net." in n
        and n.endswith(".bias")
        and n.split(".score.net.")[1].startswith(str(len(model.gtformer.decoders[0].score.net) - 1))
    }
    # The flow head's output layer starts at zero (the flow starts at the modes' flow), so its
    # hidden layer gets no gradient before that layer has moved: checked after one step below.
    hidden = {n for n, _ in model.named_parameters() if n.startswith("occformer.flow_head.net.0.")}
    missing = [
        n
        for n, p in model.named_parameters()
        if n not in invariant | hidden
        and (p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0)
    ]
    assert not missing, missing
    if hidden:
        torch.optim.SGD(model.parameters(), lr=1e-3).step()
        model.zero_grad()
        HPPLoss()(model(batch), batch)["loss"].backward()
        params = dict(model.named_parameters())
        assert all(params[n].grad is not None and params[n].grad.abs().sum() > 0 for n in hidden)


@pytest.mark.parametrize("switch", NETWORK_SWITCHES)
def test_ablation_switch_changes_computation(make_batch, switch):
    full, dc = build()
    default = getattr(full.cfg, switch)
    flipped = {"joint": "decode", "decode": "joint"}[default] if isinstance(default, str) else not default
    ablated, _ = build(**{switch: flipped})
    shared_state(full, ablated)
    batch = make_batch(dc, 1, 4)
    with torch.no_grad():
        a, b = full.eval()(batch), ablated.eval()(batch)
    diffs = [
        not torch.allclose(a.trajectories, b.trajectories),
        not torch.allclose(a.plan, b.plan),
        not torch.allclose(a.occ_joint_logits, b.occ_joint_logits),
    ]
    assert any(diffs), switch


def test_ablation_rows_build():
    dc = get_data_config("nuscenes")
    for row, changes in ABLATIONS.items():
        cfg = get_model_config("nuscenes", dc, ablation=row)
        for k, v in changes.items():
            assert getattr(cfg, k) == v
    cfg = get_model_config("nuscenes", dc, ablation="T9-3")
    assert not cfg.occ_agent_conditioned and not cfg.occ_motion_fusion


def test_t9_3_has_no_agent_occupancy(make_batch):
    dc = get_data_config("tiny")
    model = HPP(get_model_config("tiny", dc, ablation="T9-3")).eval()
    with torch.no_grad():
        out = model(make_batch(dc, 1, 0))
    assert out.occ_agent_logits is None
    assert out.occ_joint_logits.shape == (1, dc.num_occupancy_frames, dc.grid_height, dc.grid_width)


class _OpCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def _op_count(make_batch, data_cfg, **model_changes) -> int:
    model = HPP(get_model_config("tiny", data_cfg, **model_changes)).eval()
    batch = make_batch(data_cfg, 1, 0)
    with torch.no_grad(), _OpCounter() as c:
        model(batch)
    return c.count


@pytest.mark.parametrize(
    "changes", [{}, {"occ_flow_head": True, "occ_occluded_head": True, "occ_full_resolution": False}]
)
def test_no_python_loop_over_agents_or_modes(make_batch, changes):
    """The number of dispatched ops does not depend on N_A, M or N_M (nor with the occupancy-flow
    heads and the decode-grid O^A)."""
    dc = get_data_config("tiny")
    base = _op_count(make_batch, dc, **changes)
    other = _op_count(make_batch, dc.with_(num_agents=9, num_map_polylines=20), num_modes=4, **changes)
    assert other == base


def test_anchors_kmeans_and_state_dict():
    model, _ = build()
    a0 = model.gtformer.anchors.clone()
    assert a0.shape == (NUM_AGENT_TYPES, model.cfg.num_modes, 2)
    g = torch.Generator().manual_seed(0)
    ends = torch.randn(600, 2, generator=g) * 5 + torch.tensor([30.0, 0.0])
    types = torch.ones(600, dtype=torch.long)
    model.set_anchors_from_endpoints(ends.numpy(), types.numpy())
    a1 = model.gtformer.anchors
    assert not torch.allclose(a1[1], a0[1]) and torch.allclose(a1[2], a0[2])
    assert (a1[1, :, 0] - 30).abs().max() < 15
    assert "gtformer.anchors" in model.state_dict()
    again, _ = build()
    again.set_anchors_from_endpoints(ends.numpy(), types.numpy())
    torch.testing.assert_close(again.gtformer.anchors, a1)


def test_torch_export_womd_planning(make_batch):
    model, dc = build("womd_planning")
    model.eval()
    batch = make_batch(dc, 1, 0)
    args = tuple(getattr(batch, k) for k in MODEL_INPUTS)
    wrapper = HPPExportable(model).eval()
    with torch.no_grad():
        ref = wrapper(*args)
        ep = torch.export.export(wrapper, args, strict=False)
        got = ep.module()(*args)
    for r, o in zip(ref, got):
        torch.testing.assert_close(r, o, atol=1e-4, rtol=1e-4)

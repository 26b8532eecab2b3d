"""MS-OccFormer's occupancy-flow heads (occluded occupancy, backward flow), the decode-grid
variant for large grids (``occ_full_resolution`` off) and the ``womd_occflow_small`` preset."""

from __future__ import annotations

import pytest
import torch

from hpp.config import get_data_config
from hpp.inference import load_checkpoint, prediction_from_output
from hpp.metrics.occupancy_flow import flow_warp
from hpp.model import HPP, MODEL_PRESETS, get_model_config
from hpp.model.ms_occformer import MSOccFormer
from hpp.paths import TINY_CHECKPOINT
from hpp.presets import build_model, get_preset

HEADS = {"occ_flow_head": True, "occ_occluded_head": True}


def build(**changes) -> HPP:
    torch.manual_seed(0)
    return HPP(get_model_config("tiny", get_data_config("tiny"), **changes)).eval()


@pytest.mark.parametrize("name", sorted(set(MODEL_PRESETS) - {"womd_occflow_small"}))
def test_heads_are_off_in_every_existing_preset(name):
    cfg = get_model_config(name)
    assert not cfg.occ_flow_head and not cfg.occ_occluded_head and cfg.occ_full_resolution


def test_outputs_without_the_heads_are_none(make_batch):
    model = build()
    with torch.no_grad():
        out = model(make_batch(get_data_config("tiny"), 1, 0))
    assert out.occ_flow is None and out.occ_occluded_logits is None
    pred = prediction_from_output(out)
    assert pred.flow is None and pred.occluded_occupancy is None


@pytest.mark.parametrize("full_resolution", [True, False])
def test_head_shapes(make_batch, full_resolution):
    dc = get_data_config("tiny")
    model = build(**HEADS, occ_full_resolution=full_resolution)
    batch = make_batch(dc, 2, 1)
    with torch.no_grad():
        out = model(batch)
    b, t, h, w, n = 2, dc.num_occupancy_frames, dc.grid_height, dc.grid_width, dc.num_agents
    assert out.occ_flow.shape == (b, t, h, w, 2) and out.occ_occluded_logits.shape == (b, t, h, w)
    assert out.occ_joint_logits.shape == (b, t, h, w)
    assert (out.occ_agent_logits is not None) == full_resolution
    assert out.occ_agent_logits_decode.shape == (b, t, *model.cfg.decode_hw, n)
    assert torch.isfinite(out.occ_flow).all() and torch.isfinite(out.occ_occluded_logits).all()
    pred = prediction_from_output(out, agent_occupancy=True)
    assert pred.occluded_occupancy.shape == (b, t, h, w) and pred.flow.shape == (b, t, h, w, 2)
    # O^A on the data grid for the refinement, upsampled from the decode grid when that is all there is.
    assert pred.agent_occupancy.shape == (b, t, h, w, n)


def test_heads_leave_every_other_output_unchanged(make_batch):
    """The heads only add outputs (they are built last and read Q^{L,t}_occ): the same weights
    give bit-identical trajectories, plan and occupancy with the heads on or off."""
    plain = build()
    heads = build(**HEADS)
    heads.load_state_dict(plain.state_dict(), strict=False)
    batch = make_batch(get_data_config("tiny"), 2, 2)
    with torch.no_grad():
        a, b = plain(batch), heads(batch)
    for name in ("trajectories", "scores", "plan", "occ_joint_logits", "occ_agent_logits"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_shipped_tiny_checkpoint_loads_with_the_heads_off_and_its_outputs_unchanged(make_batch):
    """The shipped checkpoint predates the heads: it loads strictly with them off, and a model
    with the heads on and the checkpoint's weights predicts the same trajectories, plan and
    occupancy (the bit-for-bit check over 44 val samples is benchmarks/output_fingerprint.py)."""
    model, preset = load_checkpoint(TINY_CHECKPOINT)
    cfg = preset.model
    assert not cfg.occ_flow_head and not cfg.occ_occluded_head and cfg.occ_full_resolution
    state = torch.load(TINY_CHECKPOINT, map_location="cpu", weights_only=False)["state_dict"]
    assert set(model.state_dict()) == set(state)
    with_heads = build_model(get_preset("tiny", **HEADS)).eval()
    missing, unexpected = with_heads.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith(("occformer.flow_head", "occformer.occluded_head")) for k in missing)
    batch = make_batch(preset.data, 2, 3)
    with torch.no_grad():
        a, b = model(batch), with_heads(batch)
    for name in ("trajectories", "plan", "occ_joint_logits"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.occ_flow is None and b.occ_flow is not None


def test_ground_truth_flow_warps_the_previous_frame_onto_the_current_one(make_batch):
    """The convention every flow here follows (Waymo's): ``flow[k]`` at a cell is (d_col, d_row)
    from that cell to where its occupant was at frame k's origin. Warping the origin occupancy
    with the true flow lands on an occupied origin cell at every moving cell whose origin is in
    the grid (real scenarios, the benchmark's 256 x 256 grid); the opposite sign does not."""
    dc = get_data_config("womd_occflow_small")
    batch = make_batch(dc, 3, 0)
    rows = torch.arange(dc.grid_height, dtype=torch.float32).view(-1, 1)
    cols = torch.arange(dc.grid_width, dtype=torch.float32).view(1, -1)
    hits = {1: [], -1: []}
    for i in range(batch.batch_size):
        for k in range(dc.num_occupancy_frames):
            flow = batch.flow[i, k]
            row, col = rows + flow[..., 1], cols + flow[..., 0]
            moving = (
                (flow != 0).any(-1) & (row >= 0) & (row <= dc.grid_height - 1) & (col >= 0) & (col <= dc.grid_width - 1)
            )
            for sign in hits:
                warped = flow_warp(batch.flow_origin_occupancy[i, k], sign * flow)
                hits[sign].append((warped[moving] > 0.5).float())
    assert sum(len(h) for h in hits[1]) > 1000
    assert float(torch.cat(hits[1]).mean()) > 0.99
    assert float(torch.cat(hits[-1]).mean()) < 0.6


def test_flow_prior_of_the_logged_futures_reproduces_the_ground_truth_flow(make_batch):
    """Sign and units of the flow prior: fed the logged positions (one mode each) at the frames
    and at their flow origins, the prior's flow equals the rasterised ground truth on the moving
    agents' cells (median end-point error well below a cell; median cosine ~1: the opposite
    sign would give -1)."""
    dc = get_data_config("womd_occflow_small")
    cfg = get_model_config("womd_occflow_small")
    occ = MSOccFormer(cfg)
    batch = make_batch(dc, 3, 0)
    frames = torch.tensor(dc.occupancy_frames) - 1
    future, future_valid = batch.agent_future[..., :2], batch.agent_future_valid
    traj = future.index_select(2, frames)[:, :, None]  # (B, N, 1, T, 2)
    origin_steps = torch.tensor(dc.occupancy_frames) - dc.flow_interval  # 0 = now
    everything = torch.cat((batch.agent_history[:, :, -1:, :2], future), dim=2)
    origin = everything.index_select(2, origin_steps)[:, :, None]
    everything_valid = torch.cat((batch.agent_valid[..., None], future_valid), dim=2)
    known = future_valid.index_select(2, frames) & everything_valid.index_select(2, origin_steps)
    row, col = occ.mixture_factors(traj, torch.zeros(traj.shape[:3]), batch.agent_history[:, :, -1, 6:8])
    counted = batch.agent_valid & (batch.agent_type == 1)
    fields = occ.joint_fields(row * known[:, :, :, None, None], col, counted, occ.flow_displacement(traj, origin))
    prior = fields[..., 1:3] / (fields[..., 0:1] + 1e-4)
    cells = (batch.flow != 0).any(-1) & (batch.occ_agents & counted[:, None, None, None]).any(-1)
    assert int(cells.sum()) > 1000
    epe = (prior - batch.flow).norm(dim=-1)[cells]
    cosine = torch.nn.functional.cosine_similarity(prior[cells], batch.flow[cells], dim=-1)
    assert float(epe.median()) < 0.6 and float(cosine.median()) > 0.99


def test_untrained_flow_head_is_the_modes_flow(make_batch):
    """The learned flow is a residual that starts at zero: without the prior an untrained
    model predicts zero flow; with it, the prior alone."""
    dc = get_data_config("tiny")
    batch = make_batch(dc, 1, 0)
    with torch.no_grad():
        assert not build(occ_flow_head=True, occ_flow_prior=False)(batch).occ_flow.any()
        assert build(occ_flow_head=True)(batch).occ_flow.abs().max() > 1.0


def test_decode_grid_priors_are_the_max_pooled_mixture():
    """``occ_full_resolution`` off: the priors are built from the separable factors. For one
    mode the pooled mixture is exactly the full mixture max-pooled; with several an upper bound
    of it, in [0, 1]; the full-grid joint field is the sum over the counted agents of the full
    mixture."""
    cfg = get_model_config("tiny", occ_full_resolution=False)
    occ = MSOccFormer(cfg)
    g = torch.Generator().manual_seed(0)
    b, n, t = 2, cfg.num_agents, cfg.num_occ_frames
    size = torch.rand(b, n, 2, generator=g) * 5
    for modes in (1, cfg.num_modes):
        traj = torch.randn(b, n, modes, t, 2, generator=g) * 12
        scores = torch.randn(b, n, modes, generator=g)
        full = occ.trajectory_mixture(traj, scores, size)  # (B, T, N, H, W)
        factors = occ.mixture_factors(traj, scores, size)
        for hw in occ.hw:
            pooled = occ.pooled_mixture(*factors, hw)
            fh, fw = cfg.grid_height // hw[0], cfg.grid_width // hw[1]
            exact = full.reshape(b, t, n, hw[0], fh, hw[1], fw).amax(dim=(4, 6))
            if modes == 1:
                torch.testing.assert_close(pooled, exact)
            else:
                assert (pooled >= exact - 1e-6).all() and (pooled <= 1 + 1e-6).all()
        counted = torch.rand(b, n, generator=g) > 0.3
        joint = occ.joint_fields(*factors, counted)[..., 0]
        torch.testing.assert_close(joint, (full * counted[:, None, :, None, None]).sum(2), rtol=1e-5, atol=1e-6)


def test_occflow_small_preset_is_the_benchmark_geometry_with_a_narrow_network():
    small, full = get_preset("womd_occflow_small"), get_preset("womd_occflow")
    assert small.data.with_(name="womd_occflow") == full.data
    m = small.model
    assert (m.grid_height, m.grid_width, m.pixels_per_meter, m.ego_row, m.ego_col) == (256, 256, 3.2, 192, 128)
    assert m.occupancy_frames == (10, 20, 30, 40, 50, 60, 70, 80) and m.num_agents == 33
    assert m.occ_flow_head and m.occ_occluded_head and not m.occ_full_resolution
    assert m.decode_hw == (32, 32)
    # Table 12's reasoning depth and modes are kept.
    assert (m.occ_scales, m.num_levels, m.planner_layers, m.num_modes) == (3, 3, 3, 6)

"""End-to-end refinement: avoidance, ablation switches, never-worse, garbage in."""

from __future__ import annotations

import pytest
import torch

from hpp.refine import GridGeometry, RefineConfig, RefineContext, RefineCounter, refine_batch, refine_plan
from tests.helpers.refine import min_distance_to_agent, refine_scene, straight_scene

#: The clearance the fields ask for: at 2 sigma the field has fallen to alpha * e^-2 (13 %).
CLEARANCE_M = 2.0


@pytest.mark.parametrize("problem", ["path", "motion"])
def test_avoids_predicted_vehicle_ahead(problem):
    scene = straight_scene()
    before = min_distance_to_agent(scene["plan"], scene["predictions"])
    assert float(before) < 0.5  # the network plan collides
    res = refine_scene(scene, cfg=RefineConfig(problem=problem))
    after = min_distance_to_agent(res.plan, scene["predictions"])
    assert not res.fallback.any()
    assert float(after) >= CLEARANCE_M, float(after)
    assert (res.final_cost < res.initial_cost).all()
    assert torch.isfinite(res.plan).all()
    if problem == "motion":
        assert res.controls.shape == (1, 30, 2)
        cfg = RefineConfig()
        assert (res.controls[..., 0] <= cfg.max_accel + 1e-6).all()
        assert (res.controls[..., 1].abs() <= cfg.max_steer + 1e-6).all()


def test_guidance_off_changes_nothing():
    scene = straight_scene()
    cfg = RefineConfig(problem="path", use_occupancy=False, motion_guidance="none")
    res = refine_scene(scene, cfg=cfg)
    assert torch.allclose(res.plan, scene["plan"], atol=1e-6)
    # Sources farther than D2 from the plan's footprint (circles of the ego's width, 2 m, on
    # its axis) do not count either.
    far = dict(scene, predictions=scene["predictions"].clone())
    far["predictions"][:, 1, :, :, 1] = 4.5
    res = refine_scene(far, cfg=RefineConfig(problem="path"))
    assert torch.allclose(res.plan, scene["plan"], atol=1e-6)


def test_occupancy_guidance_and_switch():
    scene = straight_scene()
    scene["predictions"][:, 1:, :, :, 0] = -60.0  # no marginal threat
    grid = GridGeometry(occupancy_frames=(10, 20, 30), pixels_per_meter=2.0, ego_row=64, ego_col=64)
    occ = torch.zeros(1, 3, 128, 128)
    # A static blob 15 m ahead, 0.5 m left: rows 64 - 30, cols 64 - 1.
    occ[:, :, 64 - 32 : 64 - 28, 64 - 2 : 64 + 1] = 0.9
    kw = dict(scene, occupancy=occ, grid=grid)
    on = refine_scene(kw, cfg=RefineConfig(problem="path"))
    off = refine_scene(kw, cfg=RefineConfig(problem="path", use_occupancy=False))
    blob = torch.tensor([15.0, 0.5])
    d_on = (on.plan[0] - blob).norm(dim=-1).min()
    d_off = (off.plan[0] - blob).norm(dim=-1).min()
    assert float(d_off) < 1.0 and float(d_on) > float(d_off) + 1.0


def test_most_likely_mode_vs_full_guidance():
    scene = straight_scene(lead_y=0.4)
    # Mode 0 (the most likely) goes far to the left; the others stay in the lane.
    scene["predictions"][:, 1, 0, :, 1] = 8.0
    scene["scores"][:, 1] = torch.tensor([0.5, 0.1, 0.1, 0.1, 0.1, 0.1])
    full = refine_scene(scene, cfg=RefineConfig(problem="path", motion_guidance="full"))
    likely = refine_scene(scene, cfg=RefineConfig(problem="path", motion_guidance="most_likely"))
    assert (full.plan - scene["plan"]).abs().max() > 0.5  # in-lane modes are avoided
    assert torch.allclose(likely.plan, scene["plan"], atol=1e-5)  # mode 0 is out of reach


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_batch_is_independent_and_never_worse(dtype):
    g = torch.Generator().manual_seed(0)
    scenes = [
        straight_scene(lead_y=float(y), lead_x0=float(x), dtype=dtype)
        for y, x in zip(torch.rand(6, generator=g) * 2 - 1, torch.rand(6, generator=g) * 10 + 5)
    ]
    batched = {k: torch.cat([s[k] for s in scenes]) for k in scenes[0]}
    # float64: the same answer. float32: rounding differs with the batch size (vectorised
    # kernels treat a row differently depending on where it falls), and the stopping test
    # "relative decrease <= 1e-6" sits at float32 resolution, so a sample may stop one
    # iteration earlier or later; in these flat valleys that moves the plan by ~1e-3 m.
    atol = 1e-6 if dtype == torch.float64 else 3e-3
    for problem in ("path", "motion"):
        cfg = RefineConfig(problem=problem)
        res = refine_scene(batched, cfg=cfg)
        assert (res.final_cost <= res.initial_cost + 1e-6).all()
        for i in (0, 3, 5):
            single = refine_scene(scenes[i], cfg=cfg)
            assert torch.allclose(res.plan[i], single.plan[0], atol=atol), i
            assert torch.allclose(res.final_cost[i], single.final_cost[0], rtol=1e-5)


def test_logit_scores_are_softmaxed():
    scene = straight_scene()
    probs = refine_scene(scene, cfg=RefineConfig(problem="path"))
    logits = dict(scene, scores=torch.zeros_like(scene["scores"]) + 3.0)  # uniform logits
    res = refine_scene(logits, cfg=RefineConfig(problem="path"))
    assert torch.allclose(res.plan, probs.plan, atol=1e-5)


def test_garbage_inputs_never_give_nan():
    scene = straight_scene(B=2)
    counter = RefineCounter()
    # NaN predictions of one agent's modes: ignored and flagged, never propagated.
    bad = dict(scene, predictions=scene["predictions"].clone(), scores=scene["scores"].clone())
    bad["predictions"][0, 1, 2:4] = float("nan")
    bad["scores"][1, 2, 0] = float("nan")
    res = refine_scene(bad, cfg=RefineConfig(), counter=counter)
    assert torch.isfinite(res.plan).all() and torch.isfinite(res.final_cost).all()
    assert res.sanitized.tolist() == [True, True]
    # Empty occupancy, empty agents and a zero-length route.
    empty = RefineContext(
        predictions=scene["predictions"][:, :1],
        scores=scene["scores"][:, :1],
        agent_valid=scene["agent_valid"][:, :1],
        occupancy=torch.zeros(2, 3, 64, 64),
        route=torch.zeros(2, 0, 5),
        route_valid=torch.zeros(2, 0, dtype=torch.bool),
    )
    res = refine_plan(
        scene["plan"], empty, cfg=RefineConfig(), grid=GridGeometry((10, 20, 30), 1.0, 32, 32), counter=counter
    )
    assert torch.isfinite(res.plan).all() and not res.fallback.any()
    # A non-finite weight makes the cost non-finite: counted fallback to the network plan.
    res = refine_scene(scene, cfg=RefineConfig(), weights={"safety": float("nan")}, counter=counter)
    assert res.fallback.all() and res.num_fallback == 2
    assert torch.equal(res.plan, scene["plan"])
    assert counter.calls == 3 and counter.fallbacks == 2 and counter.samples == 6
    # An empty batch: an empty result, not a crash.
    res = refine_scene({k: v[:0] for k, v in scene.items()}, counter=counter)
    assert res.plan.shape == (0, 30, 2) and res.fallback.shape == (0,) and counter.calls == 4
    # A NaN plan cannot fall back to anything: clear error.
    nan_plan = scene["plan"].clone()
    nan_plan[0, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        refine_scene(dict(scene, plan=nan_plan))
    with pytest.raises(ValueError, match="plan must be"):
        refine_plan(scene["plan"][..., :1])


def test_refine_batch_reads_an_hpp_batch():
    from types import SimpleNamespace

    from hpp.config import get_data_config
    from hpp.data.batch import AGENT_FEATURES

    scene = straight_scene()
    data_cfg = get_data_config("womd_planning")
    history = torch.zeros(1, 3, 1, len(AGENT_FEATURES))
    col = AGENT_FEATURES.index
    history[..., col("cos_heading")] = 1.0
    history[..., col("length")], history[..., col("width")] = 4.5, 2.0
    history[0, 1, 0, col("x")], history[0, 1, 0, col("y")] = 12.0, 0.4  # the lead car now
    batch = SimpleNamespace(
        agent_history=history,
        agent_history_valid=torch.ones(1, 3, 1, dtype=torch.bool),
        agent_type=torch.ones(1, 3, dtype=torch.long),
        agent_valid=scene["agent_valid"],
        route=scene["route"],
        route_valid=scene["route_valid"],
        route_speed_limit=scene["route_speed_limit"],
        route_stop_s=torch.tensor([100.0]),
        route_stop_valid=torch.tensor([False]),
        ego_status=scene["ego_status"],
    )
    out = {"predictions": scene["predictions"], "scores": scene["scores"], "occupancy": torch.zeros(1, 10, 128, 128)}
    res = refine_batch(scene["plan"], out, batch, data_cfg)
    assert float(min_distance_to_agent(res.plan, scene["predictions"])) >= CLEARANCE_M


def test_red_light_stop_line_is_respected():
    scene = straight_scene()
    scene["predictions"][:, 1:, :, :, 0] = -60.0
    res = refine_scene(
        scene, route_stop_s=torch.tensor([15.0]), route_stop_valid=torch.tensor([True]), cfg=RefineConfig()
    )
    # Without the stop line the plan reaches x = 30 m; with it the ego stays near the line.
    assert float(res.plan[0, :, 0].max()) < 15.0


def test_occupied_cells_are_those_above_threshold_and_garbage_is_ignored():
    from hpp.refine.fields import _occupied_cells

    g = torch.Generator().manual_seed(3)
    occ = torch.rand(2, 3, 16, 16, generator=g) ** 4  # mostly small values
    occ[1, 2, 0, :5] = torch.tensor([float("nan"), float("inf"), -float("inf"), 2.0, -1.0])
    index, prob, sanitized = _occupied_cells(occ, threshold=0.3, max_cells=4096)
    assert sanitized.tolist() == [False, True]
    clean = torch.where(torch.isfinite(occ), occ, torch.zeros_like(occ)).clamp(0, 1).flatten(2)
    for b in range(2):
        for f in range(3):
            expected = clean[b, f][clean[b, f] > 0.3].sort(descending=True).values
            got = prob[b, f][prob[b, f] > 0]
            assert torch.allclose(got.sort(descending=True).values, expected)
            assert torch.equal(clean[b, f][index[b, f][prob[b, f] > 0]], got)
    # The cap keeps the most probable.
    _, capped, _ = _occupied_cells(occ, threshold=0.3, max_cells=5)
    assert capped.shape[-1] == 5 and torch.equal(capped, prob[..., :5])
    # End to end: non-finite occupancy is flagged and never reaches the plan.
    scene = straight_scene(B=2)
    grid = GridGeometry(occupancy_frames=(10, 20, 30), pixels_per_meter=2.0, ego_row=8, ego_col=8)
    res = refine_scene(scene, occupancy=occ, grid=grid, cfg=RefineConfig())
    assert res.sanitized.tolist() == [False, True]
    assert torch.isfinite(res.plan).all() and not res.fallback.any()


@pytest.mark.parametrize("T", [1, 2])
@pytest.mark.parametrize("problem", ["path", "motion"])
def test_tiny_horizons_without_route_or_sources(T, problem):
    scene = straight_scene(B=2, T=T)
    no_route = {k: v for k, v in scene.items() if k not in ("route", "route_valid", "route_speed_limit")}
    no_sources = dict(
        scene,
        predictions=scene["predictions"][:, :1],
        scores=scene["scores"][:, :1],
        agent_valid=scene["agent_valid"][:, :1],
    )
    for kw in (scene, no_route, no_sources):
        res = refine_scene(kw, cfg=RefineConfig(problem=problem))
        assert res.plan.shape == (2, T, 2) and torch.isfinite(res.plan).all()
        assert (res.final_cost <= res.initial_cost + 1e-6).all() and not res.fallback.any()

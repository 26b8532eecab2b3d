"""BEV rasters: geometry of the grid, the Waymo occupancy/flow definition, real scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from hpp.config import DATA_PRESETS, get_data_config
from hpp.data.raster import (
    BEV_CHANNEL_NAMES,
    ROADGRAPH_CHANNELS,
    bev_channels,
    box_points,
    ego_to_grid,
    grid_to_ego,
    in_grid,
    rasterize_sample,
    world_to_ego,
)
from hpp.data.readers import read_scenarionet
from hpp.data.scenario import HEADING, MapFeature, MapKind, ObjectType, Scenario, TrafficLights, X, Y

# ---------------------------------------------------------------------------------------------
# Helpers.
# ---------------------------------------------------------------------------------------------


def synthetic(
    tracks: list[dict], num_steps: int = 91, current_index: int = 10, map_features: tuple[MapFeature, ...] = ()
) -> Scenario:
    """A controlled scenario: each track is ``{x, y, heading, length, width, type, valid}`` with
    per-step arrays (or scalars) for x/y/heading and a (T,) bool ``valid``."""
    n = len(tracks)
    states = np.zeros((n, num_steps, 9))
    valid = np.zeros((n, num_steps), bool)
    types = np.zeros(n, np.int8)
    for i, tr in enumerate(tracks):
        states[i, :, X] = tr.get("x", 0.0)
        states[i, :, Y] = tr.get("y", 0.0)
        states[i, :, HEADING] = tr.get("heading", 0.0)
        states[i, :, 3] = tr.get("length", 4.5)
        states[i, :, 4] = tr.get("width", 2.0)
        states[i, :, 5] = 1.5
        valid[i] = tr.get("valid", np.ones(num_steps, bool))
        types[i] = tr.get("type", int(ObjectType.VEHICLE))
    return Scenario(
        scenario_id="synthetic",
        dataset="synthetic",
        source="",
        timestamps=np.arange(num_steps) * 0.1,
        dt=0.1,
        current_index=current_index,
        sdc_index=0,
        track_ids=tuple(str(i) for i in range(n)),
        object_types=types,
        states=states,
        valid=valid,
        tracks_to_predict=np.zeros(0, np.int64),
        objects_of_interest=np.zeros(0, np.int64),
        map_features=map_features,
        traffic_lights=TrafficLights.empty(num_steps),
    )


def ego_pose_of(scenario: Scenario, row: int, t: int) -> np.ndarray:
    s = scenario.states[row, t]
    return np.array([s[X], s[Y], s[HEADING]])


def slots(cfg, *rows: int) -> np.ndarray:
    out = np.full(cfg.num_agents, -1, np.int64)
    out[: len(rows)] = rows
    return out


def nearest_rows(scenario: Scenario, t: int, cfg) -> np.ndarray:
    ego = scenario.sdc_index
    dist = np.hypot(*(scenario.states[:, t, :2] - scenario.states[ego, t, :2]).T)
    dist[~scenario.valid[:, t]] = np.inf
    dist[ego] = np.inf
    order = [int(i) for i in np.argsort(dist)[: cfg.num_agents - 1] if np.isfinite(dist[i])]
    return slots(cfg, ego, *order)


def real_sample(path, cfg, t=None):
    scenario = read_scenarionet(path)
    t = scenario.current_index if t is None else t
    rows = nearest_rows(scenario, t, cfg)
    return scenario, t, rows, rasterize_sample(scenario, t, ego_pose_of(scenario, scenario.sdc_index, t), rows, cfg)


# Frame 0 at 0.5 s, frames 0.5 s apart: a clean configuration for the synthetic cases.
PLAN = get_data_config("womd_planning")


def expected_cells(length: float, width: float, heading: float, ppm: float) -> float:
    """Cells a box covers under Waymo's definition: its lattice includes the box's boundary, so
    every cell whose square the box reaches gets a point. That is the box dilated by half a cell
    (Minkowski sum with a cell): area * ppm^2 + (a + b) (|cos| + |sin|) + 1 cells with a, b the
    sides in cells, e.g. 50 cells, not 36, for a 4.5 x 2 m car at 2 px/m."""
    a, b = length * ppm, width * ppm
    return a * b + (a + b) * (abs(np.cos(heading)) + abs(np.sin(heading))) + 1.0


# ---------------------------------------------------------------------------------------------
# Helpers' geometry.
# ---------------------------------------------------------------------------------------------


def test_grid_helpers_follow_the_convention():
    cfg = PLAN
    rows, cols = ego_to_grid(np.array([[10.0, 0.0], [0.0, 5.0], [0.0, 0.0]]), cfg)
    # 10 m ahead is up (smaller row); 5 m left is towards column 0.
    assert rows.tolist() == [cfg.ego_row - 20, cfg.ego_row, cfg.ego_row]
    assert cols.tolist() == [cfg.ego_col, cfg.ego_col - 10, cfg.ego_col]
    back = grid_to_ego(rows, cols, cfg)
    np.testing.assert_allclose(back, [[10.0, 0.0], [0.0, 5.0], [0.0, 0.0]])
    assert in_grid(np.array([0, -1, 127, 128]), np.array([0, 0, 127, 0]), cfg).tolist() == [True, False, True, False]
    # World to ego: an ego at (100, 50) heading +y sees a world point 3 m further along +y ahead.
    ego_xy = world_to_ego(np.array([[100.0, 53.0], [99.0, 50.0]]), np.array([100.0, 50.0, np.pi / 2]))
    np.testing.assert_allclose(ego_xy, [[3.0, 0.0], [0.0, 1.0]], atol=1e-12)


def test_box_points_span_the_box():
    pts = box_points(np.array([[1.0, 2.0]]), np.array([np.pi / 2]), np.array([4.0]), np.array([2.0]), 48, 16)
    assert pts.shape == (1, 48 * 16, 2)
    # Heading +y: the length runs along y, the width along x; corners included.
    np.testing.assert_allclose(pts[0, :, 0].min(), 0.0, atol=1e-12)
    np.testing.assert_allclose(pts[0, :, 0].max(), 2.0, atol=1e-12)
    np.testing.assert_allclose(pts[0, :, 1].min(), 0.0, atol=1e-12)
    np.testing.assert_allclose(pts[0, :, 1].max(), 4.0, atol=1e-12)
    np.testing.assert_allclose(pts[0].mean(axis=0), [1.0, 2.0], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Synthetic, controlled cases.
# ---------------------------------------------------------------------------------------------


def cell_bounds(length: float, width: float, heading: float, ppm: float) -> tuple[float, float]:
    """Hard bounds on one box's cell count: at least (about) its area, at most the cells its
    2-cell dilation can hold (every hit cell's square intersects the box)."""
    a, b = length * ppm, width * ppm
    return 0.95 * a * b, a * b + 2 * (a + b) * (abs(np.cos(heading)) + abs(np.sin(heading))) + 4


@pytest.mark.parametrize("heading", [0.0, 0.3, np.pi / 4, 1.2, np.pi / 2])
def test_box_cell_count_matches_its_area(heading):
    # Ego at the origin facing +x; a 4.5 x 2 m vehicle ~10 m ahead, rotated by `heading`, at
    # several sub-cell positions (one position alone swings by a row or column of cells).
    rng = np.random.default_rng(0)
    for cfg in (PLAN, get_data_config("womd_occflow").with_(occupancy_include_ego=False)):
        counts = []
        for dx, dy in rng.uniform(0.0, 1.0, (8, 2)):
            scenario = synthetic([{}, {"x": 10.0 + dx, "y": 3.0 + dy, "heading": heading}])
            out = rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, 0, 1), cfg)
            counts.append(out["occ_observed"][0].sum())
            low, high = cell_bounds(4.5, 2.0, heading, cfg.pixels_per_meter)
            assert low <= counts[-1] <= high, (cfg.name, counts[-1], low, high)
            # The instance channel of slot 1 is exactly that box.
            assert np.array_equal(out["occ_agents"][0, :, :, 1], out["occ_observed"][0])
        expected = expected_cells(4.5, 2.0, heading, cfg.pixels_per_meter)
        assert abs(np.mean(counts) - expected) <= 0.10 * expected, (cfg.name, np.mean(counts), expected)


def test_agent_ahead_lands_in_the_right_cell():
    cfg = PLAN
    # Ego at world (50, -20) heading +y; the other vehicle 10 m ahead of it, same heading.
    ego_pose = np.array([50.0, -20.0, np.pi / 2])
    scenario = synthetic([{"x": 50.0, "y": -20.0, "heading": np.pi / 2}, {"x": 50.0, "y": -10.0, "heading": np.pi / 2}])
    out = rasterize_sample(scenario, 10, ego_pose, slots(cfg, 0, 1), cfg)
    occ = out["occ_observed"][0]
    assert occ[cfg.ego_row - int(10 * cfg.pixels_per_meter), cfg.ego_col]
    rows, cols = np.nonzero(occ)
    np.testing.assert_allclose(rows.mean(), cfg.ego_row - 10 * cfg.pixels_per_meter, atol=0.5)
    np.testing.assert_allclose(cols.mean(), cfg.ego_col, atol=0.5)
    # Heading up: the box is longer along rows than along columns.
    assert np.ptp(rows) > np.ptp(cols)
    # The ego (excluded from the joint occupancy in this preset) is not there.
    assert not occ[cfg.ego_row, cfg.ego_col]


def test_ego_sits_at_the_ego_cell_heading_up():
    cfg = get_data_config("womd_occflow")  # includes the ego in the ground truth
    heading = 0.7
    scenario = synthetic([{"x": 5.0, "y": 7.0, "heading": heading}])
    out = rasterize_sample(scenario, 10, np.array([5.0, 7.0, heading]), slots(cfg, 0), cfg)
    now = out["flow_origin_occupancy"][0]  # the current step
    rows, cols = np.nonzero(now)
    np.testing.assert_allclose([rows.mean(), cols.mean()], [cfg.ego_row, cfg.ego_col], atol=0.5)
    assert np.ptp(rows) + 1 == pytest.approx(4.5 * cfg.pixels_per_meter, abs=1.5)
    assert np.ptp(cols) + 1 == pytest.approx(2.0 * cfg.pixels_per_meter, abs=1.5)
    # A parked ego: every future frame is the same box; slot 0 carries it too.
    assert np.array_equal(out["occ_observed"][3], now)
    assert np.array_equal(out["occ_agents"][3, :, :, 0], now)
    assert not out["occ_agents"][..., 1:].any()


def test_observed_occluded_split():
    num_steps = 91
    late = np.zeros(num_steps, bool)
    late[30:] = True  # appears 2 s after the current step
    scenario = synthetic([{}, {"x": 10.0}, {"x": -10.0, "y": 8.0, "valid": late}])
    cfg = PLAN
    out = rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, 0, 1, 2), cfg)
    obs, occl = out["occ_observed"], out["occ_occluded"]
    r_obs = cfg.ego_row - 20
    r_occ, c_occ = cfg.ego_row + 20, cfg.ego_col - 16
    assert obs[:, r_obs, cfg.ego_col].all() and not occl[:, r_obs, cfg.ego_col].any()
    # Occluded track: absent until step 30 (frame 3 is step 10 + 20 = 30), then occluded only.
    frames_steps = 10 + np.asarray(cfg.occupancy_frames)
    assert occl[:, r_occ, c_occ].tolist() == (frames_steps >= 30).tolist()
    assert not obs[:, r_occ, c_occ].any()
    # Flow-origin occupancy sees both (at the frame before), flow needs both steps valid.
    origin_steps = frames_steps - cfg.flow_interval
    assert out["flow_origin_occupancy"][:, r_occ, c_occ].tolist() == (origin_steps >= 30).tolist()
    assert out["flow_origin_occupancy"][:, r_obs, cfg.ego_col].all()
    assert out["occ_agents"][:, r_occ, c_occ, 2].tolist() == (frames_steps >= 30).tolist()


def test_flow_of_a_straight_moving_agent():
    # Ego parked at the origin facing +x; the other agent drives +x at 10 m/s from x = -20 m.
    cfg = PLAN  # ppm 2, flow interval 5 steps = 0.5 s
    t = np.arange(91) * 0.1
    scenario = synthetic([{}, {"x": -20.0 + 10.0 * (t - 1.0), "y": 6.0}])
    out = rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, 0, 1), cfg)
    for k in range(3):
        mask = out["occ_observed"][k]
        assert mask.sum() > 20
        flow = out["flow"][k][mask]
        # dx = x(t - 0.5 s) - x(t) = -5 m forward = 10 cells further down: d_row = +10, d_col = 0.
        np.testing.assert_allclose(flow[:, 1], 10.0, atol=1e-6)
        np.testing.assert_allclose(flow[:, 0], 0.0, atol=1e-6)
        # No flow outside the occupied cells.
        assert not out["flow"][k][~mask].any()


def test_flow_is_averaged_where_agents_overlap():
    # Two stacked agents in the same place, one parked and one moving: averaged flow there.
    cfg = PLAN
    t = np.arange(91) * 0.1
    scenario = synthetic([{}, {"x": 10.0, "y": 10.0}, {"x": 10.0 + 10.0 * (t - 1.5), "y": 10.0}])
    out = rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, 0, 1, 2), cfg)
    # Frame 0 (step 15): the moving agent is at x = 10 too; it came from x = 5 (d_row = +10).
    centre = (cfg.ego_row - 20, cfg.ego_col - 20)
    np.testing.assert_allclose(out["flow"][0][centre], [0.0, 5.0], atol=1e-6)


def test_frames_past_the_log_are_empty_and_off_grid_agents_dropped():
    cfg = PLAN
    scenario = synthetic([{}, {"x": 10.0}, {"x": 500.0, "y": -300.0}, {"x": 33.0, "y": 0.0}])
    # Current step 70 of 91: frames at steps 75..120, those past 90 are empty.
    out = rasterize_sample(scenario, 70, np.zeros(3), slots(cfg, 0, 1, 2, 3), cfg)
    steps = 70 + np.asarray(cfg.occupancy_frames)
    for key in ("occ_observed", "occ_agents"):
        assert not out[key][steps >= 91].any(), key
        within = out[key][steps < 91]
        assert within.reshape(len(within), -1).any(axis=1).all(), key
    assert not out["flow"][steps >= 91].any()
    # The flow origin is one interval earlier: frame step 95 still has its origin (90) in the log.
    origin_in_log = steps - cfg.flow_interval < 91
    assert out["flow_origin_occupancy"].any(axis=(1, 2)).tolist() == origin_in_log.tolist()
    # The far agent never shows; the one straddling the top edge (x = 33 m -> rows -2..2) is cut.
    assert not out["occ_agents"][..., 2].any()
    assert out["occ_agents"][0, :, :, 3].any()
    assert out["occ_agents"][0, 0, cfg.ego_col, 3]
    # A current step near the start: history offsets before the log give empty channels.
    out = rasterize_sample(scenario, 3, np.zeros(3), slots(cfg, 0, 1, 2, 3), cfg)
    names = BEV_CHANNEL_NAMES(cfg)
    assert not out["bev_raster"][names.index("past_occupancy_-10")].any()
    assert out["bev_raster"][names.index("past_occupancy_+0")].any()


def test_input_raster_excludes_the_ego_and_draws_the_map():
    cfg = PLAN
    lane = MapFeature("1", MapKind.LANE, "LANE_SURFACE_STREET", np.array([[-50.0, 0.0, 0], [50.0, 0.0, 0]]))
    edge = MapFeature("2", MapKind.ROAD_EDGE, "ROAD_EDGE_BOUNDARY", np.array([[-50.0, 6.0, 0], [50.0, 6.0, 0]]))
    line = MapFeature("3", MapKind.ROAD_LINE, "ROAD_LINE_BROKEN_WHITE", np.array([[0.0, -3.0, 0], [20.0, -3.0, 0]]))
    walk = MapFeature(
        "4",
        MapKind.CROSSWALK,
        "CROSSWALK",
        np.array([[10.0, -5.0, 0], [14.0, -5.0, 0], [14.0, 5.0, 0], [10.0, 5.0, 0]]),
        is_polygon=True,
    )
    scenario = synthetic([{}, {"x": -10.0}], map_features=(lane, edge, line, walk))
    out = rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, 0, 1), cfg)
    bev = out["bev_raster"]
    names = BEV_CHANNEL_NAMES(cfg)
    assert bev.shape == (bev_channels(cfg), cfg.grid_height, cfg.grid_width) and len(names) == bev.shape[0]
    now = bev[names.index("past_occupancy_+0")]
    assert now[cfg.ego_row + 20, cfg.ego_col] == 1.0 and now[cfg.ego_row, cfg.ego_col] == 0.0
    lanes = bev[names.index("lane_centers")]
    assert lanes[:, cfg.ego_col].all() and lanes.sum() == cfg.grid_height
    edges = bev[names.index("road_edges")]
    assert edges[:, cfg.ego_col - 12].all() and edges.sum() == cfg.grid_height
    lines = bev[names.index("road_lines")]
    assert lines[cfg.ego_row - 40 : cfg.ego_row + 1, cfg.ego_col + 6].all() and lines.sum() == 41
    walks = bev[names.index("crosswalks")]
    # A 4 x 10 m rectangle: (8+1) x (20+1) cells with the outline.
    assert walks.sum() == 9 * 21
    assert walks[cfg.ego_row - 24, cfg.ego_col] == 1.0
    assert set(np.unique(bev)) <= {0.0, 1.0}


def test_malformed_inputs_raise():
    cfg = PLAN
    scenario = synthetic([{}, {"x": 10.0}])
    with pytest.raises(ValueError, match="agent_rows must have shape"):
        rasterize_sample(scenario, 10, np.zeros(3), np.array([0, 1]), cfg)
    with pytest.raises(ValueError, match="track rows"):
        rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, 0, 5), cfg)
    with pytest.raises(ValueError, match="ego"):
        rasterize_sample(scenario, 10, np.zeros(3), slots(cfg, -1, 1), cfg)
    with pytest.raises(ValueError, match="ego_pose"):
        rasterize_sample(scenario, 10, np.zeros(2), slots(cfg, 0, 1), cfg)
    with pytest.raises(ValueError, match="current_index"):
        rasterize_sample(scenario, 91, np.zeros(3), slots(cfg, 0, 1), cfg)


# ---------------------------------------------------------------------------------------------
# Real scenarios.
# ---------------------------------------------------------------------------------------------

EXPECTED_DTYPES = {
    "bev_raster": np.float32,
    "occ_agents": np.bool_,
    "occ_observed": np.bool_,
    "occ_occluded": np.bool_,
    "flow": np.float32,
    "flow_origin_occupancy": np.bool_,
}


@pytest.mark.parametrize("preset", sorted(DATA_PRESETS))
def test_shapes_dtypes_per_preset_on_real_data(womd_pickles, preset):
    cfg = get_data_config(preset)
    scenario, t, rows, out = real_sample(womd_pickles[1], cfg)
    h, w, f, a = cfg.grid_height, cfg.grid_width, cfg.num_occupancy_frames, cfg.num_agents
    shapes = {
        "bev_raster": (bev_channels(cfg), h, w),
        "occ_agents": (f, h, w, a),
        "occ_observed": (f, h, w),
        "occ_occluded": (f, h, w),
        "flow": (f, h, w, 2),
        "flow_origin_occupancy": (f, h, w),
    }
    assert set(out) == set(shapes)
    for key, shape in shapes.items():
        assert out[key].shape == shape, key
        assert out[key].dtype == EXPECTED_DTYPES[key], key
    assert np.isfinite(out["bev_raster"]).all() and np.isfinite(out["flow"]).all()
    assert len(BEV_CHANNEL_NAMES(cfg)) == bev_channels(cfg)
    assert BEV_CHANNEL_NAMES(cfg)[-4:] == ROADGRAPH_CHANNELS
    # Real scenes have a road and traffic around the ego.
    assert out["bev_raster"][-4:-1].any() and out["occ_observed"].any()
    # Padding slots are empty; flow only where there is (observed or occluded) occupancy.
    assert not out["occ_agents"][..., rows < 0].any()
    joint = out["occ_observed"] | out["occ_occluded"]
    assert not out["flow"][~joint].any()


def test_real_vehicle_areas_and_positions(womd_pickles):
    cfg = PLAN
    ratios = []
    for path in womd_pickles[:6]:
        scenario = read_scenarionet(path)
        t = scenario.current_index
        rows = nearest_rows(scenario, t, cfg)
        pose = ego_pose_of(scenario, scenario.sdc_index, t)
        out = rasterize_sample(scenario, t, pose, rows, cfg)
        step = t + cfg.occupancy_frames[0]
        for slot, row in enumerate(rows):
            if row < 0 or not scenario.valid[row, step] or scenario.object_types[row] != ObjectType.VEHICLE:
                continue
            length, width = scenario.states[row, step, 3:5]
            centre = world_to_ego(scenario.states[row, step, :2], pose)
            r, c = ego_to_grid(centre, cfg)
            margin = 0.5 * np.hypot(length, width) * cfg.pixels_per_meter + 1
            if not (margin <= r < cfg.grid_height - margin and margin <= c < cfg.grid_width - margin):
                continue  # cut by the grid edge
            inst = out["occ_agents"][0, :, :, slot]
            assert inst[r, c], (path.name, slot)  # the centre cell is covered
            heading = scenario.states[row, step, HEADING] - pose[2]
            low, high = cell_bounds(length, width, heading, cfg.pixels_per_meter)
            assert low <= inst.sum() <= high, (path.name, slot, inst.sum(), low, high)
            ratios.append(inst.sum() / expected_cells(length, width, heading, cfg.pixels_per_meter))
    assert len(ratios) >= 10
    assert abs(np.mean(ratios) - 1.0) <= 0.10, np.mean(ratios)


def test_real_ego_is_at_its_cell(womd_pickles):
    cfg = get_data_config("womd_occflow")
    scenario, t, rows, out = real_sample(womd_pickles[0], cfg)
    now = out["flow_origin_occupancy"][0]
    assert now[cfg.ego_row, cfg.ego_col]
    ego_box = box_points(
        np.zeros((1, 2)),
        np.zeros(1),
        scenario.states[rows[0], t, 3],
        scenario.states[rows[0], t, 4],
        cfg.box_points_length,
        cfg.box_points_width,
    )
    r, c = ego_to_grid(ego_box[0], cfg)
    assert now[r, c].all()
    # The ego's future is its own slot; the real ego drives forward: frame 0 is mostly ahead.
    fut_rows, _ = np.nonzero(out["occ_agents"][0, :, :, 0])
    assert fut_rows.mean() <= cfg.ego_row + 0.5


def reference_rasters(scenario: Scenario, t: int, pose: np.ndarray, rows: np.ndarray, cfg) -> dict[str, np.ndarray]:
    """A slow, loop-per-agent transcription of the definition (module docstring) to check the
    vectorised rasteriser against."""
    h, w, nf = cfg.grid_height, cfg.grid_width, cfg.num_occupancy_frames
    ego = int(rows[0])

    def cells(track: int, step: int):
        if not (0 <= step < scenario.num_steps and scenario.valid[track, step]):
            return None
        s = scenario.states[track, step]
        centre = world_to_ego(s[:2], pose)[None]
        pts = box_points(
            centre, np.array([s[HEADING] - pose[2]]), s[3], s[4], cfg.box_points_length, cfg.box_points_width
        )[0]
        return ego_to_grid(pts, cfg)

    out = {
        "occ_observed": np.zeros((nf, h, w), bool),
        "occ_occluded": np.zeros((nf, h, w), bool),
        "flow_origin_occupancy": np.zeros((nf, h, w), bool),
        "occ_agents": np.zeros((nf, h, w, cfg.num_agents), bool),
    }
    flow_sum, flow_n = np.zeros((nf, h, w, 2)), np.zeros((nf, h, w))
    for k, frame in enumerate(cfg.occupancy_frames):
        step = t + frame * cfg.step_stride
        origin = step - cfg.flow_interval * cfg.step_stride
        for track in range(scenario.num_tracks):
            gt = int(scenario.object_types[track]) in cfg.occupancy_types and (
                cfg.occupancy_include_ego or track != ego
            )
            now = cells(track, step)
            slot = np.nonzero(rows == track)[0]
            if now is not None:
                inside = in_grid(*now, cfg)
                r, c = now[0][inside], now[1][inside]
                if len(slot):
                    out["occ_agents"][k, r, c, slot[0]] = True
                if gt:
                    key = "occ_observed" if scenario.valid[track, t] else "occ_occluded"
                    out[key][k, r, c] = True
                    before = cells(track, origin)
                    if before is not None:
                        d = np.stack([before[1] - now[1], before[0] - now[0]], axis=-1)[inside]
                        np.add.at(flow_sum[k], (r, c), d)
                        np.add.at(flow_n[k], (r, c), 1)
            before = cells(track, origin)
            if gt and before is not None:
                inside = in_grid(*before, cfg)
                out["flow_origin_occupancy"][k, before[0][inside], before[1][inside]] = True
    out["flow"] = np.where(flow_n[..., None] > 0, flow_sum / np.maximum(flow_n, 1)[..., None], 0.0)
    return out


@pytest.mark.parametrize("preset", ["womd_planning", "womd_occflow"])
def test_matches_a_loop_reference_on_real_data(womd_pickles, preset):
    cfg = get_data_config(preset)
    scenario, t, rows, out = real_sample(womd_pickles[5], cfg)  # has occluded agents
    ref = reference_rasters(scenario, t, ego_pose_of(scenario, scenario.sdc_index, t), rows, cfg)
    for key, expected in ref.items():
        got = out[key]
        # float32 vs float64 point arithmetic may round a point sitting on a cell border the other
        # way; allow a handful of such cells.
        if got.dtype == bool:
            assert np.count_nonzero(got != expected) <= 0.002 * expected.sum() + 2, key
        else:
            assert np.mean(np.abs(got - expected) > 1e-4) <= 0.001, key
        assert expected.any(), key

"""Reference route, goal and ego status on real WOMD scenarios."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hpp.config import DATA_PRESETS
from hpp.data.features import ego_pose_of, world_to_ego, wrap_angle
from hpp.data.readers import read_scenarionet
from hpp.data.route import ROUTE_SOURCES, build_route, lane_graph, reset_route_source_counts, route_source_counts
from hpp.data.sampling import sample_indices
from hpp.data.scenario import MapKind

CFG = DATA_PRESETS["womd_planning"]


@pytest.fixture(scope="module")
def routes(womd_pickles):
    """(scenario, current_index, ego_row, Route) for 2 samples of every 3rd WOMD pickle."""
    out = []
    for path in womd_pickles[::3]:
        scenario = read_scenarionet(path)
        pairs = sample_indices(scenario, CFG)
        for c, e in pairs[:1] + pairs[-1:]:
            out.append((scenario, c, e, build_route(scenario, c, e, CFG)))
    assert len(out) > 40
    return out


def test_route_geometry(routes):
    sources = set()
    for scenario, c, e, route in routes:
        r = route.route
        sources.add(route.source)
        assert r.shape == (CFG.route_points, 5) and np.isfinite(r).all()
        assert route.route_valid.all()
        # starts near the ego (on the start lane's centre line, or at the ego for the fallback)
        limit = 4.0 if route.source.startswith("lane_graph") else 0.5
        assert np.hypot(*r[0, :2]) <= limit + 1e-3, (scenario.source, c, route.source, r[0])
        # s: 0 at the start, monotonic at the spacing; points consistent with s
        np.testing.assert_allclose(r[:, 4], np.arange(CFG.route_points) * CFG.route_spacing_m, atol=1e-4)
        step = np.hypot(*np.diff(r[:, :2], axis=0).T)
        assert (step <= CFG.route_spacing_m + 1e-3).all() and (step > 0.5 * CFG.route_spacing_m).all()
        # heading continuity and agreement with the direction of travel
        assert (np.abs(wrap_angle(np.diff(r[:, 2]))) < 0.6).all(), (scenario.source, c)
        direction = np.arctan2(np.diff(r[:, 1]), np.diff(r[:, 0]))
        assert np.median(np.abs(wrap_angle(direction - r[:-1, 2]))) < 0.1
        # roughly along the ego's heading at the start
        assert abs(float(wrap_angle(r[0, 2]))) < np.pi / 3 + 0.2
        assert ((route.route_speed_limit >= 0) & (route.route_speed_limit < 60)).all()
    assert {"lane_graph", "trajectory"} <= sources


def test_route_follows_the_logged_future(routes):
    """Where the ego moves, its logged positions (within the route's reach) lie near the route."""
    close = total = 0
    for scenario, c, e, route in routes:
        pose = ego_pose_of(scenario, c, e)
        steps = np.arange(c + 1, min(scenario.num_steps, c + 51))
        steps = steps[scenario.valid[e, steps]]
        future = world_to_ego(scenario.states[e, steps, :2], pose)
        if not len(future) or np.hypot(*future[-1]) < 10:
            continue
        d = np.hypot(future[:, None, 0] - route.route[None, :, 0], future[:, None, 1] - route.route[None, :, 1]).min(1)
        total += 1
        close += np.median(d) < 3.0
    assert total > 20 and close / total > 0.85, (close, total)


def test_goal_and_ego_status(routes):
    for scenario, c, e, route in routes:
        steps = c + np.arange(1, CFG.plan_steps + 1)
        steps = steps[(steps < scenario.num_steps)]
        steps = steps[scenario.valid[e, steps]]
        expected = world_to_ego(scenario.states[e, steps[-1], :2], ego_pose_of(scenario, c, e))
        np.testing.assert_allclose(route.goal, expected, atol=1e-3)
        vx, vy, speed, accel, yaw_rate = route.ego_status
        assert speed >= 0 and abs(np.hypot(vx, vy) - speed) < 1e-4
        assert abs(accel) < 30 and abs(yaw_rate) < 5


def test_fallback_without_lanes(womd_pickles):
    scenario = read_scenarionet(womd_pickles[8])
    c, e = sample_indices(scenario, CFG)[0]
    no_lanes = dataclasses.replace(
        scenario, map_features=tuple(f for f in scenario.map_features if f.kind != MapKind.LANE)
    )
    reset_route_source_counts()
    route = build_route(no_lanes, c, e, CFG)
    assert route.source == "trajectory" and route_source_counts()["trajectory"] == 1
    assert set(route_source_counts()) == set(ROUTE_SOURCES)
    np.testing.assert_allclose(route.route[0, :2], [0, 0], atol=1e-6)
    assert not route.route_stop_valid and (route.route_speed_limit == 0).all()
    assert np.isfinite(route.route).all()


def test_inferred_links_when_the_map_has_none(womd_pickles):
    scenario = read_scenarionet(womd_pickles[0])  # a cache without lane links
    lanes = [f for f in scenario.map_features if f.kind == MapKind.LANE]
    assert not any(f.exit_lanes for f in lanes)
    graph = lane_graph(scenario)
    assert graph.inferred and sum(len(x) for x in graph.exits) > 0
    for lane, exits in enumerate(graph.exits):
        for nxt in exits:
            assert np.hypot(*(graph.points[nxt][0] - graph.points[lane][-1])) < 1.5


def test_red_light_stop_on_route(womd_pickles):
    found = 0
    for path in womd_pickles:
        scenario = read_scenarionet(path)
        if not scenario.traffic_lights.lane_ids:
            continue
        for c, e in sample_indices(scenario, CFG):
            route = build_route(scenario, c, e, CFG)
            if route.route_stop_valid:
                assert 0 <= float(route.route_stop_s) <= (CFG.route_points - 1) * CFG.route_spacing_m
                found += 1
        if found >= 3:
            break
    assert found >= 3

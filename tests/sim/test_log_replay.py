import json
import math

import numpy as np
import pytest

from hpp.config import get_data_config
from hpp.data.readers import read_scenarios
from hpp.sim.follower import BicycleFollower
from hpp.sim.log_replay import LogReplayConfig, simulate_log_replay
from hpp.sim.planners import ConstantVelocityPlanner, LogPlanner
from hpp.sim.report import SUMMARY_KEYS, summarize
from tests.helpers.sim import make_scenario, track


class Counting:
    """Wraps a planner and records the steps it was called at."""

    def __init__(self, inner):
        self.inner, self.name, self.dt = inner, inner.name, inner.dt
        self.exact_execution = getattr(inner, "exact_execution", False)
        self.steps: list[int] = []

    def plan(self, scenario, current_index, ego_row):
        self.steps.append(int(current_index))
        return self.inner.plan(scenario, current_index, ego_row)


class StopPlanner:
    name, dt = "stop", 0.1

    def plan(self, scenario, current_index, ego_row):
        return np.zeros((50, 3))


@pytest.fixture(scope="module")
def womd(womd_pickles):
    scenarios = [next(read_scenarios(p)) for p in womd_pickles[:6]]
    return [s for s in scenarios if s.num_steps > s.current_index + 50][:4]


@pytest.mark.parametrize("hz", [2.0, 10.0])
def test_expert_log_replay_is_perfect(womd, hz):
    records = [simulate_log_replay(s, LogPlanner(), LogReplayConfig(replan_hz=hz)).stats for s in womd]
    summary = summarize(records)
    assert summary["num_scenarios"] == len(womd) >= 3
    assert summary["success_rate"] == 1.0 and summary["collision_rate"] == 0.0 and summary["off_route_rate"] == 0.0
    for key in ("pos_err_3s", "pos_err_5s", "pos_err_8s"):
        assert summary[key] < 1e-6, key
    for r in records:
        assert r["end_reason"] == "end_of_log"
        assert math.isclose(r["progress_m"], r["log_progress_m"], rel_tol=1e-6)
        assert math.isclose(r["acc"], r["log_acc"], rel_tol=1e-4, abs_tol=1e-6)


def test_bicycle_follower_tracks_the_expert_closely(womd):
    s = womd[0]
    r = simulate_log_replay(
        s, LogPlanner(), LogReplayConfig(replan_hz=2.0, max_steps=50), follower=BicycleFollower()
    ).stats
    assert r["success"] == 1.0 and r["follower"] == "bicycle"
    assert r["pos_err_3s"] < 0.3 and r["pos_err_5s"] < 0.3


@pytest.mark.parametrize("hz,every", [(2.0, 5), (10.0, 1)])
def test_replanning_rate_is_honoured(womd, hz, every):
    s = womd[0]
    planner = Counting(ConstantVelocityPlanner())
    res = simulate_log_replay(s, planner, LogReplayConfig(replan_hz=hz, max_steps=40))
    steps = res.end_index - res.start_index
    assert res.stats["replan_every_steps"] == every
    assert res.stats["planner_calls"] == len(planner.steps) == math.ceil(steps / every)
    assert planner.steps == list(range(res.start_index, res.start_index + steps, every))


def test_constant_velocity_rear_ends_a_braking_lead(lead_braking_scenario):
    cv = simulate_log_replay(lead_braking_scenario, ConstantVelocityPlanner(), LogReplayConfig(replan_hz=2.0)).stats
    assert cv["collision"] == 1.0 and cv["success"] == 0.0 and cv["end_reason"] == "collision"
    assert cv["collided_with"] == "t1" and cv["collision_at_fault"] == 1.0
    assert cv["collision_predicted"] == 1.0
    # Ego front reaches the stopped lead's rear (36.25 - 2.4 m) at ~3.1 s after t = 0.
    assert 28 <= cv["collision_step"] <= 34
    for follower in (None, BicycleFollower()):
        log = simulate_log_replay(
            lead_braking_scenario, LogPlanner(), LogReplayConfig(replan_hz=2.0), follower=follower
        ).stats
        assert log["collision"] == 0.0 and log["success"] == 1.0 and log["end_reason"] == "end_of_log"
        assert log["pos_err_8s"] < (1e-6 if follower is None else 0.2)
    summary = summarize([cv])
    assert summary["collision_rate"] == 1.0 and summary["success_rate"] == 0.0


def test_background_collision_counts_only_in_the_all_agents_variant(lead_braking_scenario):
    # An adjacent-lane car 2.5 m to the side is always the nearest agent, so with N_A = 2 it is
    # the only "predicted" agent; the lead is background. Stop before the ego gets closer to
    # the lead than to the neighbour.
    s = lead_braking_scenario
    t = 0.1 * np.arange(91)
    side = track(10.0 * t + 1.0, 2.5)
    scenario = make_scenario([s.states[0], s.states[1], side], scenario_id="background")
    cfg = get_data_config("womd_planning").with_(num_agents=2)
    r = simulate_log_replay(
        scenario, ConstantVelocityPlanner(), LogReplayConfig(replan_hz=10.0, max_steps=22), data_cfg=cfg
    ).stats
    assert r["collision"] == 1.0 and r["collided_with"] == "t1"
    assert r["collision_predicted"] == 0.0 and r["success_predicted"] == 1.0


def test_rear_end_by_a_logged_vehicle_is_not_at_fault():
    t = 0.1 * np.arange(91)
    ego = track(10.0 * t, 0.0)
    follower = track(10.0 * t - 8.0, 0.0)
    scenario = make_scenario([ego, follower], scenario_id="rear_end")
    r = simulate_log_replay(scenario, StopPlanner(), LogReplayConfig(replan_hz=2.0)).stats
    assert r["collision"] == 1.0 and r["collided_with"] == "t1"
    assert r["collision_at_fault"] == 0.0


def test_summary_keys(womd):
    rec = simulate_log_replay(womd[0], ConstantVelocityPlanner(), LogReplayConfig(max_steps=20)).stats
    summary = summarize([rec, rec])
    assert list(summary)[: len(SUMMARY_KEYS) - 1] == list(SUMMARY_KEYS[:-1])
    assert summary["num_scenarios"] == 2 and len(summary["per_scenario"]) == 2
    json.dumps(summary, allow_nan=False)  # strict JSON (NaN -> null)

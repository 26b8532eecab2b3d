import math

import numpy as np
import pytest

pytest.importorskip("highway_env")

from hpp.config import get_data_config  # noqa: E402
from hpp.data.batch import collate  # noqa: E402
from hpp.data.features import build_sample  # noqa: E402
from hpp.data.scenario import MapKind  # noqa: E402
from hpp.sim.interactive import HighwayEnvAdapter, run_interactive_episode  # noqa: E402
from hpp.sim.planners import ConstantVelocityPlanner  # noqa: E402
from hpp.sim.report import summarize  # noqa: E402

CFG = get_data_config("womd_planning")
SMALL = {"highway": {"vehicles_count": 12}, "merge": {}, "roundabout": {}, "intersection": {}}


@pytest.mark.parametrize("scene", ["highway", "merge", "roundabout", "intersection"])
def test_adapter_produces_valid_batches(scene):
    env = HighwayEnvAdapter(scene, data_cfg=CFG, config=SMALL[scene])
    try:
        env.reset(0)
        for _ in range(3):  # a short history
            env.step(np.zeros((10, 3)) + np.r_[env.ego_state()[:2], 0.0], env.ego_state(), 0)
        sc = env.observe()
        assert sc.sdc_index == 0 and sc.current_index == CFG.history_steps - 1
        assert sc.valid[0, sc.current_index - 3 : sc.current_index + 1].all()
        assert sc.num_tracks >= 2 and sc.valid[1:, sc.current_index].any()
        kinds = sc.map_feature_counts()
        assert kinds.get(MapKind.LANE.value, 0) >= 1
        ego = env.ego_state()
        assert np.allclose(sc.states[0, sc.current_index, [0, 1, 6]], ego[:3])
        batch = collate([build_sample(sc, sc.current_index, sc.sdc_index, CFG)])
        assert batch.agent_valid[0, 0] and batch.agent_valid[0, 1:].any()
        assert batch.map_valid[0].sum() > 0 and batch.route_valid[0].all()
        assert abs(float(batch.agent_history[0, 0, -1, 0])) < 1e-5  # ego at the origin
        for name, value in batch.tensor_fields().items():
            if value.is_floating_point():
                assert bool(value.isfinite().all()), name
        # The route starts at the ego and heads forward.
        route = batch.route[0].numpy()
        assert np.hypot(*route[0, :2]) < 3.0 and route[20, 0] > 10.0
        # Ego-frame velocity of the ego is forward (the frame flip keeps x forward, y left).
        assert batch.ego_status[0, 0] > 0 and abs(float(batch.ego_status[0, 1])) < 1e-3
    finally:
        env.close()


@pytest.mark.parametrize("hz,every", [(2.0, 5), (10.0, 1)])
def test_interactive_episode_counts_and_stats(hz, every):
    env = HighwayEnvAdapter("highway", data_cfg=CFG, config={"vehicles_count": 12})

    class Counting(ConstantVelocityPlanner):
        calls = 0

        def plan(self, *a):
            Counting.calls += 1
            return super().plan(*a)

    try:
        res = run_interactive_episode(env, Counting(), seed=3, replan_hz=hz, duration_s=2.0)
    finally:
        env.close()
    steps = len(res.executed) - 1
    assert res.stats["planner_calls"] == Counting.calls == math.ceil(steps / every)
    assert res.stats["end_reason"] in ("collision", "off_road", "arrived", "time_limit")
    assert res.stats["progress_m"] > 0
    summary = summarize([res.stats])
    assert summary["num_scenarios"] == 1 and summary["pos_err_3s"] is None


def test_constant_velocity_leaves_the_roundabout_road():
    env = HighwayEnvAdapter("roundabout", data_cfg=CFG)
    try:
        res = run_interactive_episode(env, ConstantVelocityPlanner(), seed=0, replan_hz=2.0, duration_s=6.0)
    finally:
        env.close()
    # Driving straight at the roundabout's central island leaves the road.
    assert res.stats["success"] == 0.0 and res.stats["end_reason"] in ("off_road", "collision")

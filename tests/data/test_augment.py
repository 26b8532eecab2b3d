"""Mirror augmentation on real WOMD scenarios: the reflection is exact in every tensor."""

from __future__ import annotations

import numpy as np
import pytest

from hpp.config import get_data_config
from hpp.data.augment import mirror_scenario
from hpp.data.batch import AGENT_FEATURES
from hpp.data.dataset import ScenarioDataset, split_of
from hpp.data.features import build_sample
from hpp.data.readers import read_scenarios
from hpp.data.sampling import sample_indices
from hpp.data.scenario import HEADING, VY, Y

CFG = get_data_config("tiny")


@pytest.fixture(scope="module")
def scenario(womd_pickles):
    return next(iter(read_scenarios(womd_pickles[0])))


def test_mirror_reflects_tracks_map_and_lights(scenario):
    mirrored = mirror_scenario(scenario)
    valid = scenario.valid
    assert np.array_equal(mirrored.states[..., Y][valid], -scenario.states[..., Y][valid])
    assert np.array_equal(mirrored.states[..., VY][valid], -scenario.states[..., VY][valid])
    turned = np.exp(1j * mirrored.states[..., HEADING]) * np.exp(1j * scenario.states[..., HEADING])
    assert np.allclose(turned[valid], 1.0, atol=1e-9)  # heading -> -heading (mod 2 pi)
    assert np.abs(mirrored.states[..., HEADING]).max() <= np.pi
    for before, after in zip(scenario.map_features, mirrored.map_features):
        assert np.array_equal(after.points[..., 1], -before.points[..., 1])
        assert np.array_equal(after.points[..., 0], before.points[..., 0])
        assert after.left_neighbors == before.right_neighbors and after.right_neighbors == before.left_neighbors
    assert np.array_equal(mirrored.traffic_lights.states, scenario.traffic_lights.states)
    assert mirrored.scenario_id == scenario.scenario_id and mirrored.metadata["mirrored"]
    assert split_of(mirrored.scenario_id, mirrored.metadata) == split_of(scenario.scenario_id, scenario.metadata)
    # Reflecting twice gives the log back.
    twice = mirror_scenario(mirrored)
    assert np.allclose(twice.states[valid], scenario.states[valid], atol=1e-9)
    assert scenario.metadata.get("mirrored") is None  # the original is untouched


def test_mirrored_sample_is_the_reflected_sample(scenario):
    current, ego = sample_indices(scenario, CFG, every_agent_ego=True)[-1]
    a = build_sample(scenario, current, ego, CFG)
    b = build_sample(mirror_scenario(scenario), current, ego, CFG)
    # Ego frame: y, sin(heading) and vy change sign, the rest is equal.
    sign = np.where(np.isin(AGENT_FEATURES, ("y", "sin_heading", "vy")), -1.0, 1.0).astype(np.float32)
    assert np.array_equal(b.agent_history, a.agent_history * sign)
    assert np.array_equal(b.agent_valid, a.agent_valid)
    assert np.array_equal(b.agent_future[..., :2], a.agent_future[..., :2] * np.float32([1, -1]))
    assert np.array_equal(b.goal, a.goal * np.float32([1, -1]))
    assert np.array_equal(b.route[..., :2], a.route[..., :2] * np.float32([1, -1]))
    assert np.array_equal(b.map_points[..., :2], a.map_points[..., :2] * np.float32([1, -1]))
    # Grid: column c <-> 2 * ego_col - c (column 0 has no partner on the even-sized grid).
    c = CFG.ego_col
    assert np.array_equal(b.bev_raster[..., 1:], a.bev_raster[..., :, 2 * c : 0 : -1])
    assert np.array_equal(b.occ_observed[..., 1:], a.occ_observed[..., :, 2 * c : 0 : -1])
    assert a.occ_observed.any(), "the sample must have occupancy for the check to mean something"


def test_mirror_dataset_doubles_and_indexes(womd_pickles):
    plain = ScenarioDataset(womd_pickles[:1], CFG, split=None)
    doubled = ScenarioDataset(womd_pickles[:1], CFG, split=None, mirror=True)
    n = len(plain)
    assert len(doubled) == 2 * n > 0
    assert np.array_equal(doubled[0].agent_history, plain[0].agent_history)
    assert np.array_equal(doubled[n].agent_history[..., 1], -plain[0].agent_history[..., 1])
    assert np.array_equal(doubled[-1].agent_history[..., 1], -plain[n - 1].agent_history[..., 1])
    with pytest.raises(IndexError):
        doubled[2 * n]

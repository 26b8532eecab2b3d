"""Scenario -> ScenarioNet copies for MetaDrive (no MetaDrive needed): 2 Hz -> 10 Hz resampling and
a round trip through our own ScenarioNet reader."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hpp.data.readers import read_scenarios
from hpp.data.scenario import HEADING
from hpp.sim.metadrive_convert import resample_scenario, write_converted
from tests.helpers.sim import make_scenario, track


def test_resample_2hz_to_10hz_interpolates_and_masks_gaps():
    t = 0.5 * np.arange(9)
    ego = track(3.0 * t, 0.0, dt=0.5)
    other = track(10.0 + 2.0 * t, 3.7, dt=0.5)
    other[:, HEADING] = np.where(np.arange(9) % 2 == 0, 3.0, -3.0)  # across +-pi, 0.28 rad apart
    sc = make_scenario([ego, other], num_steps=9, dt=0.5, current_index=2)
    sc.valid[1, 5] = False
    out = resample_scenario(sc, 0.1)
    assert out.num_steps == 41 and out.dt == 0.1 and out.current_index == 10
    assert np.allclose(out.timestamps, 0.1 * np.arange(41))
    assert np.allclose(out.states[0, :, 0], 3.0 * 0.1 * np.arange(41))
    # other: invalid on (2.0, 3.0) s around the missing 2.5 s keyframe, valid at 2.0 s and 3.0 s
    assert out.valid[1, 20] and out.valid[1, 30] and not out.valid[1, 21:30].any()
    h = out.states[1, :6, HEADING]  # 3.0 -> -3.0 the short way, through pi (not through 0)
    assert np.all(np.abs(h) > 2.99) and abs(abs(h[2]) - (np.pi - 0.0283)) < 0.02
    assert out.metadata["resampled_from_dt"] == 0.5
    assert resample_scenario(out, 0.1) is out


def test_converted_pickle_round_trips(tmp_path, womd_tfrecords):
    if not womd_tfrecords:
        pytest.skip("no WOMD TFRecords")
    sc = next(read_scenarios(womd_tfrecords[0]))
    sc = dataclasses.replace(sc, dt=0.1)
    path = write_converted(sc, tmp_path)
    assert path.parent == tmp_path / "converted" and path.suffix == ".pkl"
    back = next(read_scenarios(path))
    assert back.track_ids == sc.track_ids and back.sdc_index == sc.sdc_index
    assert np.array_equal(back.valid, sc.valid)
    assert np.allclose(back.states[sc.valid], sc.states[sc.valid], atol=1e-2)  # float32 storage
    assert len(back.map_features) == len(sc.map_features)
    assert back.traffic_lights.lane_ids == sc.traffic_lights.lane_ids
    assert np.array_equal(back.traffic_lights.states, sc.traffic_lights.states)

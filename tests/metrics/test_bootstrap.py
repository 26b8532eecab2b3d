"""Scenario-level bootstrap: intervals reflect the number of scenarios, not of samples."""

import numpy as np
import pytest

from hpp.metrics.bootstrap import scenario_bootstrap


def test_clustered_samples_give_the_width_of_their_scenarios():
    # Two scenarios of 100 identical samples each: only two independent values. A per-sample
    # bootstrap would claim about +-0.07; resampling scenarios spans both values.
    values = np.r_[np.zeros(100), np.ones(100)]
    ids = ["a"] * 100 + ["b"] * 100
    out = scenario_bootstrap(values, ids, num_resamples=4000)
    assert out["mean"] == pytest.approx(0.5)
    assert out["low"] == pytest.approx(0.0) and out["high"] == pytest.approx(1.0)
    assert out["num_scenarios"] == 2 and out["num_samples"] == 200


def test_many_independent_scenarios_and_nans():
    rng = np.random.default_rng(0)
    values = rng.normal(1.0, 1.0, 400)
    values[::50] = np.nan  # not measured
    ids = [f"s{i}" for i in range(400)]
    out = scenario_bootstrap(values, ids)
    assert out["num_samples"] == 392
    assert out["low"] < np.nanmean(values) < out["high"]
    assert 0.1 < out["high"] - out["low"] < 0.3  # ~ 4 / sqrt(392)
    with pytest.raises(ValueError):
        scenario_bootstrap(values[:3], ids)
    empty = scenario_bootstrap([np.nan], ["x"])
    assert empty["num_scenarios"] == 0 and np.isnan(empty["mean"])

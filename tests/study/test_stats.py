"""Study protocol v2 statistics (hpp.study.stats): Holm-Bonferroni on known p-values, the
seed-pooled bootstrap against the one-seed scenario bootstrap, and the verdict rule (interval,
Holm-adjusted p and seed spread must all agree)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hpp.metrics.bootstrap import scenario_bootstrap
from hpp.study.stats import holm, pooled_bootstrap, verdict


def test_holm_on_known_p_values():
    # Worked example (Holm 1979 / any textbook): sorted 0.01, 0.02, 0.03, 0.04 with K = 4
    # -> 0.04, 0.06, 0.06 (monotone: max with the previous), 0.06.
    assert holm([0.01, 0.04, 0.03, 0.02]) == pytest.approx([0.04, 0.06, 0.06, 0.06])
    # Capped at 1; input order kept; a claim not evaluated (NaN) counts as p = 1 in the family.
    assert holm([0.5, 0.001, math.nan]) == pytest.approx([1.0, 0.003, 1.0])
    assert holm([0.2]) == [0.2] and holm([]) == []
    # Holm rejects at 0.05 what Bonferroni does and sometimes more, never less.
    p = [0.011, 0.012, 0.013, 0.2]
    assert sum(x < 0.05 for x in holm(p)) == 3 and sum(min(1, 4 * x) < 0.05 for x in p) == 2
    assert holm([0.011, 0.02, 0.04]) == pytest.approx([0.033, 0.04, 0.04])


def test_pooled_bootstrap_with_one_seed_is_the_scenario_bootstrap():
    rng = np.random.default_rng(3)
    values = rng.normal(0.2, 1.0, size=40)
    values[5] = np.nan
    ids = [f"s{i // 4}" for i in range(40)]
    pooled = pooled_bootstrap(values[None], ids, num_resamples=500)
    plain = scenario_bootstrap(values, ids, num_resamples=500)
    for key in ("mean", "low", "high", "num_samples", "num_scenarios"):
        assert pooled[key] == plain[key], key
    assert math.isnan(pooled["seed_range"]) and pooled["num_seeds"] == 1


def test_pooled_bootstrap_averages_seeds_per_sample_and_reports_their_spread():
    ids = [f"s{i // 2}" for i in range(20)]
    base = np.linspace(-1.0, 1.0, 20)
    per_seed = np.stack([base + 1.0, base + 2.0, base + 3.0])
    out = pooled_bootstrap(per_seed, ids, num_resamples=400)
    assert out["mean"] == pytest.approx(2.0)
    assert out["per_seed"] == pytest.approx([1.0, 2.0, 3.0])
    assert out["seed_range"] == pytest.approx(2.0) and out["seed_sd"] == pytest.approx(1.0)
    assert out["low"] > 0 and out["p_value"] == pytest.approx(2 / 401)  # every resample > 0
    # A sample one seed did not measure is the mean of the others.
    per_seed[0, 0] = np.nan
    assert pooled_bootstrap(per_seed, ids, num_resamples=10)["num_samples"] == 20
    zero = pooled_bootstrap(np.zeros((3, 20)), ids, num_resamples=50)
    assert (zero["mean"], zero["low"], zero["high"], zero["p_value"]) == (0.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="scenario ids"):
        pooled_bootstrap(per_seed, ids[:-1])


def _effect(mean, low, high, seed_range):
    return {"mean": mean, "low": low, "high": high, "seed_range": seed_range, "num_samples": 10}


@pytest.mark.parametrize(
    "effect, lower_is_better, p_holm, expected",
    [
        # Worse in the paper's direction, significant after Holm, seeds agree: reproduced.
        (_effect(0.10, 0.05, 0.2, 0.04), True, 0.01, "reproduced"),
        # A higher-is-better metric: "worse" is negative.
        (_effect(-0.10, -0.2, -0.05, 0.04), False, 0.01, "reproduced"),
        # The other way round, seeds agreeing: not reproduced.
        (_effect(-0.10, -0.2, -0.05, 0.04), True, 0.01, "not reproduced"),
        # The interval includes zero.
        (_effect(0.10, -0.05, 0.2, 0.01), True, 0.01, "inconclusive (interval includes zero)"),
        # The interval excludes zero but Holm does not reject.
        (_effect(0.10, 0.05, 0.2, 0.01), True, 0.08, "inconclusive (interval excludes zero, but Holm"),
        # Significant, but one seed's effect is as far from another's as the effect is large.
        (_effect(0.10, 0.05, 0.2, 0.10), True, 0.01, "inconclusive (seed spread >= effect"),
        (_effect(0.10, 0.05, 0.2, 0.25), True, 0.01, "inconclusive (seed spread >= effect"),
        # One seed: the spread is unknown, so it cannot be reproduced.
        (_effect(0.10, 0.05, 0.2, math.nan), True, 0.01, "inconclusive (one seed"),
        (None, True, 1.0, "not evaluated"),
        ({"mean": math.nan, "low": math.nan, "high": math.nan, "num_samples": 0}, True, 1.0, "not evaluated"),
    ],
)
def test_verdict_needs_interval_holm_and_seed_spread(effect, lower_is_better, p_holm, expected):
    assert verdict(effect, lower_is_better, p_holm, alpha=0.05).startswith(expected)

"""The study's statistics (protocol v2): seed-pooled paired scenario bootstrap, the seed spread
of an effect, Holm-Bonferroni over the study's claims, and the verdict rule.

* **Pooling over seeds** (:func:`pooled_bootstrap`): a row trained with seeds ``s = 1..S`` has one
  value per (seed, sample). A paired effect pairs seed ``s`` of the row with seed ``s`` of its
  reference (same samples; the seeds' data orders are the same for both), so for each sample
  ``d_s(i) = row_s(i) - ref_s(i)``; the pooled effect of sample ``i`` is the mean over seeds
  ``d(i) = mean_s d_s(i)`` and the interval resamples whole *scenarios* of these pooled values
  (the samples of one scenario are not independent). The interval therefore covers the choice of
  scenarios for the mean model of these seeds; what another seed would do is the seed spread's
  job, not the interval's.
* **Seed spread**: the per-seed effects ``D_s = mean_i d_s(i)`` (same samples), their range
  ``max_s D_s - min_s D_s`` and standard deviation. The verdict uses the range (with 3 seeds
  about 1.7 SDs): an effect no larger than the distance between two seeds' effects is not
  told apart from training noise.
* **p-values**: two-sided percentile-bootstrap p of "mean effect = 0" from the same resamples as
  the interval, ``p = min(1, 2 min(#{theta* <= 0} + 1, #{theta* >= 0} + 1) / (R + 1))`` (an
  interval that excludes 0 has p below 1 - confidence). The smallest p is ``2 / (R + 1)``: a
  study with K claims needs ``R >= 2 K / alpha`` resamples for Holm to be able to reject at all.
* **Holm-Bonferroni** (:func:`holm`): the p-values of all K claims of the study (a claim not
  evaluated yet counts with p = 1, so K is the number of claims in the study file) are
  adjusted, ``p~_(j) = max_{k <= j} min(1, (K - k + 1) p_(k))`` in ascending order; family-wise
  error alpha = 1 - ``eval.confidence``.
* **Verdict** (:func:`verdict`): *reproduced* when the unadjusted interval excludes zero in the
  paper's direction, the Holm-adjusted p is below alpha, and the seed range is smaller than
  the absolute effect (at least two seeds); *not reproduced* when the same holds in the other
  direction; otherwise *inconclusive*, with the first condition that failed.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from hpp.metrics.bootstrap import resample_scenario_means


def pooled_bootstrap(
    per_seed: np.ndarray,
    scenarios: Sequence[str],
    num_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Seed-pooled mean of ``per_seed (S, N)`` (one row per seed, NaN = not measured) with its
    scenario-bootstrap interval, two-sided p-value of "mean = 0" and the per-seed means.

    Returns ``{"mean", "low", "high", "p_value", "num_samples", "num_scenarios", "num_seeds",
    "per_seed": [S means], "seed_range", "seed_sd"}`` (NaN where nothing was measured;
    ``seed_range`` / ``seed_sd`` NaN with one seed). With one seed this is
    :func:`hpp.metrics.bootstrap.scenario_bootstrap` (same resamples, same interval).
    """
    v = np.atleast_2d(np.asarray(per_seed, dtype=np.float64))
    ids = np.asarray(list(scenarios))
    if v.shape[1] != ids.shape[0]:
        raise ValueError(f"{v.shape[1]} values per seed but {ids.shape[0]} scenario ids")
    finite = np.isfinite(v)
    counts_per_sample = finite.sum(0)
    # The mean over the seeds that measured the sample (NaN where none did).
    pooled = np.where(counts_per_sample > 0, np.where(finite, v, 0.0).sum(0) / np.maximum(counts_per_sample, 1), np.nan)
    per_seed_means = [float(np.nanmean(row)) if np.isfinite(row).any() else math.nan for row in v]
    measured = [m for m in per_seed_means if math.isfinite(m)]
    spread = (max(measured) - min(measured)) if len(measured) > 1 else math.nan
    sd = float(np.std(measured, ddof=1)) if len(measured) > 1 else math.nan
    nan = math.nan
    ok = np.isfinite(pooled)
    out = {
        "num_seeds": int(v.shape[0]),
        "per_seed": per_seed_means,
        "seed_range": float(spread),
        "seed_sd": sd,
    }
    resampled = resample_scenario_means(pooled[ok], ids[ok], num_resamples, seed)
    if resampled is None:
        return {"mean": nan, "low": nan, "high": nan, "p_value": nan, "num_samples": 0, "num_scenarios": 0, **out}
    mean, stats, num_samples, num_scenarios = resampled
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    below, above = int((stats <= 0).sum()), int((stats >= 0).sum())
    p_value = min(1.0, 2.0 * (min(below, above) + 1) / (num_resamples + 1))
    return {
        "mean": mean,
        "low": float(low),
        "high": float(high),
        "p_value": float(p_value),
        "num_samples": num_samples,
        "num_scenarios": num_scenarios,
        **out,
    }


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values, in the input order (NaN counts as 1: a claim not
    measured stays in the family and is never rejected)."""
    p = np.asarray([1.0 if not math.isfinite(x) else float(x) for x in p_values], dtype=np.float64)
    k = len(p)
    if k == 0:
        return []
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (k - np.arange(k)) * p[order])
    adjusted_sorted = np.maximum.accumulate(scaled)
    adjusted = np.empty(k)
    adjusted[order] = adjusted_sorted
    return [float(x) for x in adjusted]


REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
NOT_EVALUATED = "not evaluated"


def verdict(effect: dict | None, lower_is_better: bool, adjusted_p: float, alpha: float) -> str:
    """The verdict of a claim "``row`` is worse than ``reference``" from its pooled effect
    ``row - reference`` (:func:`pooled_bootstrap`'s dict; worse = positive for a lower-is-better
    metric), its Holm-adjusted p and the family-wise ``alpha`` (see the module docstring)."""
    if effect is None or effect.get("num_samples", 0) == 0 or not math.isfinite(effect["mean"]):
        return NOT_EVALUATED
    sign = 1.0 if lower_is_better else -1.0
    worse_mean = sign * effect["mean"]
    worse_low, worse_high = sorted((sign * effect["low"], sign * effect["high"]))
    if worse_low <= 0 <= worse_high:
        return "inconclusive (interval includes zero)"
    direction = REPRODUCED if worse_low > 0 else NOT_REPRODUCED
    if not (math.isfinite(adjusted_p) and adjusted_p < alpha):
        return f"inconclusive (interval excludes zero, but Holm-adjusted p = {adjusted_p:.3g} >= {alpha:g})"
    spread = effect.get("seed_range", math.nan)
    if not math.isfinite(spread):
        return "inconclusive (one seed: the seed spread is unknown)"
    if spread >= abs(worse_mean):
        return "inconclusive (seed spread >= effect: training noise could give it)"
    return direction

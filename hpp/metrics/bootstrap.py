"""Intervals over scenarios: the samples of one scenario (consecutive current steps, every
agent as ego) are not independent, so intervals resample whole scenarios (cluster bootstrap)."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def scenario_bootstrap(
    values: Sequence[float] | np.ndarray,
    scenarios: Sequence[str],
    num_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict:
    """Mean of per-sample ``values`` (e.g. paired differences; NaN = not measured) with a
    percentile interval from resampling ``scenarios`` with replacement.

    Returns ``{"mean", "low", "high", "num_samples", "num_scenarios"}`` (NaN where nothing was
    measured). The statistic of a resample is the mean over all its scenarios' samples (a
    scenario drawn twice counts twice).
    """
    v = np.asarray(values, dtype=np.float64)
    ids = np.asarray(list(scenarios))
    if v.shape != ids.shape:
        raise ValueError(f"{v.shape[0]} values but {ids.shape[0]} scenario ids")
    ok = np.isfinite(v)
    resampled = resample_scenario_means(v[ok], ids[ok], num_resamples, seed)
    nan = float("nan")
    if resampled is None:
        return {"mean": nan, "low": nan, "high": nan, "num_samples": 0, "num_scenarios": 0}
    mean, stats, num_samples, num_scenarios = resampled
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return {
        "mean": mean,
        "low": float(low),
        "high": float(high),
        "num_samples": num_samples,
        "num_scenarios": num_scenarios,
    }


def resample_scenario_means(
    values: np.ndarray, scenarios: np.ndarray, num_resamples: int, seed: int
) -> tuple[float, np.ndarray, int, int] | None:
    """The cluster bootstrap itself, for finite ``values (N,)`` with their ``scenarios (N,)``:
    ``(mean, (num_resamples,) resampled means, num_samples, num_scenarios)``, or ``None`` when
    there is no value. The statistic of a resample is the mean over all its scenarios' samples."""
    names, group = np.unique(scenarios, return_inverse=True)
    groups = len(names)
    if groups == 0:
        return None
    sums = np.bincount(group, weights=values, minlength=groups)
    counts = np.bincount(group, minlength=groups).astype(np.float64)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, groups, size=(num_resamples, groups))
    stats = sums[draws].sum(1) / counts[draws].sum(1)
    return float(sums.sum() / counts.sum()), stats, int(counts.sum()), groups

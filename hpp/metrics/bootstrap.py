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
    v, ids = v[ok], ids[ok]
    names, group = np.unique(ids, return_inverse=True)
    G = len(names)
    nan = float("nan")
    if G == 0:
        return {"mean": nan, "low": nan, "high": nan, "num_samples": 0, "num_scenarios": 0}
    sums = np.bincount(group, weights=v, minlength=G)
    counts = np.bincount(group, minlength=G).astype(np.float64)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, G, size=(num_resamples, G))
    stats = sums[draws].sum(1) / counts[draws].sum(1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return {
        "mean": float(sums.sum() / counts.sum()),
        "low": float(low),
        "high": float(high),
        "num_samples": int(counts.sum()),
        "num_scenarios": int(G),
    }

"""Training curves from a run's CSV log (``RUN/logs/metrics.csv`` written by `hpp train`)."""

from __future__ import annotations

import csv
import os
from pathlib import Path

from hpp.viz import save_figure

#: Training loss terms; the occupancy-flow ones are logged only by a model with those heads
#: (a term a run did not log is left out of the plot).
LOSS_TERMS = (
    "loss",
    "imitation",
    "interaction",
    "occupancy",
    "attention_mask",
    "plan",
    "observed_xe",
    "occluded_xe",
    "flow",
    "flow_trace",
)
VAL_KEYS = (
    "val/loss",
    "val/motion/minADE",
    "val/motion/minFDE",
    "val/planning/l2_1s",
    "val/planning/l2_3s",
    "val/occupancy/auc_observed",
    "val/occupancy/flow_grounded_auc",
    "val/occupancy/epe",
)


def read_metrics(metrics_csv: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a run's ``metrics.csv`` and of the parts logged before each ``--resume``
    (``metrics_before_step{N}.csv`` beside it, written by :func:`hpp.train.train`), in step
    order; an earlier part's rows at or after the step its successor resumed from are dropped
    (they were logged after the checkpoint the run went on from)."""
    path = Path(metrics_csv)
    parts = sorted(
        path.parent.glob("metrics_before_step*.csv"), key=lambda p: int(p.stem.removeprefix("metrics_before_step"))
    )
    rows: list[dict[str, str]] = []
    for part in parts:
        resumed_at = int(part.stem.removeprefix("metrics_before_step"))
        with open(part, newline="") as handle:
            rows = [r for r in rows if int(r["step"]) < resumed_at]
            rows += [r for r in csv.DictReader(handle) if int(r["step"]) < resumed_at]
    if path.exists():
        with open(path, newline="") as handle:
            rows += list(csv.DictReader(handle))
    return rows


def plot_training_curves(
    metrics_csv: str | os.PathLike,
    out_png: str | os.PathLike,
    smooth: int = 25,
    baseline: dict[str, float] | None = None,
) -> Path:
    """Left: every training loss term per step (moving average over ``smooth`` steps); right:
    the validation metrics per epoch, with optional constant-velocity reference lines
    (``baseline`` maps a ``VAL_KEYS`` name to its value)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = read_metrics(metrics_csv)
    fig, (ax_train, ax_val) = plt.subplots(1, 2, figsize=(13, 4.8))
    for term in LOSS_TERMS:
        key = f"train/{term}_step"
        points = [(int(r["step"]), float(r[key])) for r in rows if r.get(key)]
        if not points:
            continue
        steps, values = map(np.asarray, zip(*points))
        kernel = np.ones(min(smooth, len(values))) / min(smooth, len(values))
        ax_train.plot(steps[len(kernel) - 1 :], np.convolve(values, kernel, mode="valid"), label=term)
    ax_train.set_yscale("symlog", linthresh=0.1)  # the Gaussian NLL can go negative
    ax_train.set_xlabel("step")
    ax_train.set_title(f"training losses (moving average of {smooth} steps)")
    ax_train.legend(fontsize=8)
    for key in VAL_KEYS:
        points = [(int(float(r["epoch"])), float(r[key])) for r in rows if r.get(key)]
        if not points:
            continue
        epochs, values = zip(*points)
        (line,) = ax_val.plot(epochs, values, "o-", label=key.removeprefix("val/"))
        if baseline and key in baseline:
            ax_val.axhline(baseline[key], color=line.get_color(), ls=":", lw=1)
    ax_val.set_yscale("symlog", linthresh=1.0)  # a loss of ~10-100 beside AUCs in [0, 1]
    if all(value >= 0 for line in ax_val.get_lines() for value in line.get_ydata()):
        ax_val.set_ylim(bottom=0.0)
    ax_val.set_xlabel("epoch")
    ax_val.set_title("validation (dotted: constant velocity)" if baseline else "validation")
    ax_val.legend(fontsize=8)
    return save_figure(fig, out_png, dpi=100)

"""Cross-checks against Waymo's official metric code, which needs TensorFlow.

The main environment stays free of TensorFlow: arrays are saved to a folder and
``waymo_official.py`` (beside this file) runs on them in the *reference environment*, a second
virtual environment (``make reference-env`` builds ``.venv-ref``: tensorflow-cpu 2.13.1,
waymo-open-dataset-tf-2-12-0 1.6.7 installed with ``--no-deps``, immutabledict). Its Python is
``$HPP_REFERENCE_PYTHON`` or ``<repo>/.venv-ref/bin/python``.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path
from typing import Optional

import numpy as np

from hpp.metrics.womd import WaymoMotionConfig, WaymoMotionInputs

SCRIPT = Path(__file__).with_name("waymo_official.py")
REPO = Path(__file__).resolve().parents[3]
#: Official occupancy-flow field -> key of :class:`~hpp.metrics.OccupancyFlowMetrics`.
OCC_FIELD_KEYS = {
    "vehicles_observed_auc": "auc_observed",
    "vehicles_occluded_auc": "auc_occluded",
    "vehicles_observed_iou": "soft_iou_observed",
    "vehicles_occluded_iou": "soft_iou_occluded",
    "vehicles_flow_epe": "epe",
    "vehicles_flow_warped_occupancy_auc": "flow_grounded_auc",
    "vehicles_flow_warped_occupancy_iou": "flow_grounded_soft_iou",
}


class ReferenceUnavailable(RuntimeError):
    """The reference environment is missing or broken."""


def reference_python() -> Optional[Path]:
    """The reference environment's interpreter, or None when it is not there."""
    env = os.environ.get("HPP_REFERENCE_PYTHON")
    path = Path(env) if env else REPO / ".venv-ref" / "bin" / "python"
    return path if path.exists() else None


def motion_case(name: str, inputs: WaymoMotionInputs, config: WaymoMotionConfig, folder: Path) -> dict:
    """Save ``inputs`` under ``folder`` and describe the op run on them."""
    path = Path(folder) / f"{name}.npz"
    np.savez(path, **inputs.numpy())
    return {"name": name, "kind": "motion", "npz": str(path), "config_text": config.to_text()}


def occupancy_case(name: str, folder: Path, **arrays: np.ndarray) -> dict:
    """Save the grids (``true_observed``, ``true_occluded``, ``true_flow``, ``flow_origin``,
    ``pred_observed``, ``pred_occluded``, ``pred_flow``; ``(S, K, H, W[, 2])``)."""
    path = Path(folder) / f"{name}.npz"
    np.savez(path, **{k: np.asarray(v, dtype=np.float32) for k, v in arrays.items()})
    return {"name": name, "kind": "occupancy", "npz": str(path)}


def run_reference(cases: list[dict], folder: Path, timeout: float = 900.0) -> dict:
    """Run every case in one reference-environment process; ``{case name: result}``.

    Raises:
        ReferenceUnavailable: no reference environment, or the script failed.
    """
    python = reference_python()
    if python is None:
        raise ReferenceUnavailable(
            "no reference environment: run `make reference-env` (builds .venv-ref) or set HPP_REFERENCE_PYTHON"
        )
    folder = Path(folder)
    request, out = folder / "request.json", folder / "official.json"
    request.write_text(json.dumps({"out": str(out), "cases": cases}))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.setdefault("OMP_NUM_THREADS", "1")
    proc = subprocess.run(
        [str(python), str(SCRIPT), str(request)], capture_output=True, text=True, timeout=timeout, env=env
    )
    if proc.returncode != 0 or not out.exists():
        raise ReferenceUnavailable(f"{python} {SCRIPT.name} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(out.read_text())


def official_motion_table(result: dict, config: WaymoMotionConfig) -> dict[tuple[str, float, str], float]:
    """The op's output as ``{(breakdown, seconds, metric): value}`` like
    :class:`~hpp.metrics.womd.WaymoMotionChallengeMetrics` (the op's -1 "no prediction of this
    type" becomes NaN)."""
    seconds = {step: sec for (step, _, _), sec in zip(config.step_configurations, config.measure_seconds)}
    table = {}
    for metric, values in result["values"].items():
        for name, value in values.items():
            prefix, step = name.rsplit("_", 1)
            breakdown = prefix[len("TYPE_") :] if prefix.startswith("TYPE_") else prefix
            table[(breakdown, seconds[int(step)], metric)] = math.nan if value == -1.0 else float(value)
    return table

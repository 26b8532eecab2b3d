"""Table 5 by horizon: AUC-obs., EPE-f. and AUC-FT per occupancy frame, for occupancy-flow
checkpoints beside constant velocity, the same network untrained, and zero flow.

    .venv/bin/python benchmarks/occflow_breakdown.py [--checkpoint hpp/assets/hpp_womd_occflow_small.pt]
        [--split val] [--max-samples N] [--json PATH]

Why the extra rows: EPE is measured only on the cells whose true flow is non-zero, and the
flow-traced AUC multiplies the predicted occupancy by the *true* flow-origin occupancy warped
with the predicted flow. Constant velocity (Waymo's baseline) draws its flow only on its own
boxes, so where a box has drifted off the true one its flow is zero, while any flow field that
is dense around the agents scores better on both metrics. The untrained network of the same
preset (seed 0) is such a field: its decoders start at the constant-velocity forecast and its
flow head at the displacement field of those modes (``occ_flow_prior``). It separates what
training adds from what the architecture gives. Zero flow gives the scale of EPE (the mean
true flow length).

Per frame k (1 s ... 8 s), per sample: the Waymo metric of that waypoint where it has ground
truth (:func:`hpp.metrics.occupancy_flow.occupancy_flow_metrics_batched` with
``per_waypoint``), then the mean over the samples. The last column pools every (sample,
waypoint) with ground truth; ``hpp eval`` averages each sample's waypoints first, so the two
differ a little (shipped model, val: AUC-obs. 59.3 here, 58.8 there).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: The reported Table 5 columns (occupancy_flow_metrics_batched's keys).
KEYS = ("auc_observed", "epe", "flow_grounded_auc")


def per_frame_metrics(batch, occupancy, occluded, flow):
    """``{key: (B, K) values, NaN where the waypoint has no ground truth for the key}``."""
    import torch

    from hpp.metrics.per_sample import batch_occupancy_flow_metrics

    res = batch_occupancy_flow_metrics(batch, occupancy, occluded, flow, per_waypoint=True)
    return {key: torch.where(res[key][1], res[key][0], torch.nan) for key in KEYS if key in res}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", nargs="+", default=None, help="default: the shipped occupancy-flow model")
    parser.add_argument("--data", default=os.environ.get("HPP_DATA", str(REPO.parent / "shared" / "data")))
    parser.add_argument("--split", default="val", choices=["train", "val"])
    parser.add_argument("--max-samples", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--json", default=None, metavar="PATH")
    args = parser.parse_args(argv)

    import numpy as np
    import torch
    from torch.utils.data import DataLoader, Subset
    from tqdm import tqdm

    from hpp.data.batch import collate
    from hpp.data.dataset import ScenarioDataset
    from hpp.inference import constant_velocity, load_checkpoint, predict
    from hpp.metrics.suite import TABLE5_COLUMNS
    from hpp.paths import OCCFLOW_CHECKPOINT
    from hpp.presets import build_model

    torch.set_num_threads(1)
    models = {}
    preset = None
    for path in args.checkpoint or [OCCFLOW_CHECKPOINT]:
        model, loaded = load_checkpoint(path)
        if preset is not None and loaded.name != preset.name:
            raise SystemExit(f"{path}: preset {loaded.name!r}, the others are {preset.name!r}")
        if not (loaded.model.occ_flow_head and loaded.model.occ_occluded_head):
            raise SystemExit(f"{path}: preset {loaded.name!r} has no occupancy-flow heads")
        preset = loaded
        models[Path(path).name] = model
    torch.manual_seed(0)
    models[f"{preset.name} untrained (seed 0)"] = build_model(preset).eval()
    dataset = ScenarioDataset([Path(args.data) / "womd"], preset.data, split=args.split)
    view = dataset if args.max_samples is None else Subset(dataset, range(min(args.max_samples, len(dataset))))
    loader = DataLoader(view, batch_size=args.batch_size, collate_fn=collate)
    rows: dict[str, dict[str, list[torch.Tensor]]] = {}

    def add(name, values):
        for key, v in values.items():
            rows.setdefault(name, {}).setdefault(key, []).append(v)

    for batch in tqdm(loader, desc="occflow breakdown", unit="batch", file=sys.stderr):
        for name, model in models.items():
            pred = predict(model, batch, preset.data)
            add(name, per_frame_metrics(batch, pred.occupancy, pred.occluded_occupancy, pred.flow))
        cv = constant_velocity(batch, preset.data)
        add("constant velocity", per_frame_metrics(batch, cv.occupancy, None, cv.flow))
        zero = per_frame_metrics(batch, cv.occupancy, None, torch.zeros_like(cv.flow))
        add("zero flow (EPE only)", {"epe": zero["epe"]})

    seconds = [f * preset.data.dt for f in preset.data.occupancy_frames]
    results: dict[str, dict[str, list[float]]] = {}
    for name, keys in rows.items():
        results[name] = {}
        for key, parts in keys.items():
            values = torch.cat(parts).numpy()  # (S, K)
            per_frame = [float(np.nanmean(col)) if np.isfinite(col).any() else float("nan") for col in values.T]
            results[name][key] = per_frame + [float(np.nanmean(values))]
    header = " | ".join(f"{label:>5}" for label in [f"{s:g} s" for s in seconds] + ["all"])
    columns = {key: (label, scale) for key, label, scale, _ in TABLE5_COLUMNS}
    for key in KEYS:
        label, scale = columns[key]
        print(f"\n{label} ({'cells' if key == 'epe' else '%'}) by horizon ({len(view)} samples)")
        print(f"{'method':<40} | {header}")
        for name, res in results.items():
            if key in res:
                print(f"{name:<40} | " + " | ".join(f"{scale * v:5.1f}" for v in res[key]))
    if args.json:
        Path(args.json).write_text(json.dumps({"seconds": seconds, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

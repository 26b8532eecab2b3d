"""The before/after check of refactors: one sha256 over a checkpoint's features and outputs.

Runs the checkpoint (default: the shipped ``hpp/assets/hpp_tiny.pt``) on every
``--every``-th sample of the val split and hashes the input features (agent history, map,
route, goal, ego status, BEV raster, observed occupancy) and the outputs (trajectories, scores,
plan, occupancy, refined plan) as raw bytes. A refactor that claims bit-identical behaviour
prints the same hash before and after::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/output_fingerprint.py

One thread, so that the reduction order, hence every bit, does not depend on the machine's
thread count.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402 (after the thread settings)
from torch.utils.data import DataLoader, Subset  # noqa: E402

from hpp.data.batch import collate  # noqa: E402
from hpp.data.dataset import ScenarioDataset  # noqa: E402
from hpp.inference import load_checkpoint, predict  # noqa: E402
from hpp.paths import ASSETS  # noqa: E402

#: The checkpoint hashed by default: the tiny one, pinned by name (not ``DEFAULT_CHECKPOINT``,
#: which may move to another model) so that hashes stay comparable across commits.
CHECKPOINT = ASSETS / "hpp_tiny.pt"

#: Batch fields hashed (the network's main inputs and the occupancy ground truth).
FEATURES = ("agent_history", "map_points", "route", "goal", "ego_status", "bev_raster", "occ_observed")
#: Prediction fields hashed.
OUTPUTS = ("trajectories", "scores", "plan", "occupancy", "refined_plan")


def fingerprint(checkpoint: str, data: str, every: int, batch_size: int = 8) -> tuple[str, int]:
    """``(sha256 hex digest, number of samples)`` over the val samples ``0, every, 2 * every, ...``."""
    model, preset = load_checkpoint(checkpoint)
    dataset = ScenarioDataset([os.path.join(data, "womd")], preset.data, split="val")
    subset = Subset(dataset, range(0, len(dataset), every))
    digest = hashlib.sha256()
    for batch in DataLoader(subset, batch_size=batch_size, collate_fn=collate):
        for name in FEATURES:
            digest.update(getattr(batch, name).numpy().tobytes())
        prediction = predict(model, batch, preset.data, preset.refine)
        for name in OUTPUTS:
            digest.update(getattr(prediction, name).numpy().tobytes())
    return digest.hexdigest(), len(subset)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(CHECKPOINT), help=f"default {CHECKPOINT}")
    parser.add_argument(
        "--data",
        default=os.environ.get("HPP_DATA", str(REPO.parent / "shared" / "data")),
        help="data root holding womd/ (default: $HPP_DATA, else ../shared/data of the repository)",
    )
    parser.add_argument("--every", type=int, default=7, help="hash every N-th val sample")
    args = parser.parse_args()
    torch.set_num_threads(1)
    digest, count = fingerprint(args.checkpoint, args.data, args.every)
    print(f"samples {count}")
    print(digest)


if __name__ == "__main__":
    main()

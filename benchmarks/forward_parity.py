"""Before/after check of a speed change that must not move the network's outputs beyond 1e-5.

``--dump OUT`` runs the network (eval mode, one thread) and saves every tensor of its output
(``HPPOutput`` and the nested occupancy output, flattened by name) for

* the shipped default checkpoint on every ``--every``-th val sample (real scenes), and
* each preset of ``--presets`` at random initialisation on a random batch of its shapes
  (seed 0; the larger presets ship no checkpoint);

``--compare A B`` prints, per model and output, the largest absolute difference and exits 1 if
any exceeds ``--tol``. For the "before" side, run ``--dump`` from a checkout of the old commit
(``git worktree add /tmp/before COMMIT``, then ``--source /tmp/before``)::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/forward_parity.py --source /tmp/before --dump /tmp/before.pt
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/forward_parity.py --dump /tmp/after.pt
    .venv/bin/python benchmarks/forward_parity.py --compare /tmp/before.pt /tmp/after.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(HERE / "benchmarks"))
from _common import use_checkout_from_argv  # noqa: E402

use_checkout_from_argv(HERE)
sys.path.append(str(HERE))  # tests.helpers of this checkout

import torch  # noqa: E402

DEFAULT_PRESETS = ("womd_planning", "womd_small")


def flatten(value, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor of a (nested) output dataclass / list, by dotted name."""
    out: dict[str, torch.Tensor] = {}
    if isinstance(value, torch.Tensor):
        out[prefix] = value.detach().float().contiguous().clone()
    elif dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            out.update(flatten(getattr(value, f.name), f"{prefix}.{f.name}" if prefix else f.name))
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            out.update(flatten(v, f"{prefix}[{i}]"))
    return out


def dump(path: Path, presets, every: int, data: str) -> None:
    from torch.utils.data import DataLoader, Subset

    import hpp
    from hpp.config import get_data_config
    from hpp.data.batch import collate
    from hpp.data.dataset import ScenarioDataset
    from hpp.inference import DEFAULT_CHECKPOINT, load_checkpoint
    from hpp.model import HPP, MODEL_INPUTS, get_model_config
    from tests.helpers.model import random_batch

    print(f"hpp from {Path(hpp.__file__).parent}")
    torch.set_num_threads(1)
    result: dict[str, dict[str, torch.Tensor]] = {}
    model, preset = load_checkpoint(DEFAULT_CHECKPOINT)
    model.eval()
    dataset = ScenarioDataset([os.path.join(data, "womd")], preset.data, split="val")
    subset = Subset(dataset, range(0, len(dataset), every))
    parts: dict[str, list[torch.Tensor]] = {}
    with torch.inference_mode():
        for batch in DataLoader(subset, batch_size=8, collate_fn=collate):
            for name, t in flatten(model(batch)).items():
                parts.setdefault(name, []).append(t)
    result["default_checkpoint"] = {k: torch.cat(v) if v[0].dim() else torch.stack(v) for k, v in parts.items()}
    print(f"default checkpoint: {len(subset)} val samples, {len(parts)} outputs")
    for name in presets:
        dc = get_data_config(name)
        torch.manual_seed(0)
        net = HPP(get_model_config(name, dc)).eval()
        batch = random_batch(dc, 2, seed=0)
        with torch.inference_mode():
            result[name] = flatten(net({k: getattr(batch, k) for k in MODEL_INPUTS}))
        print(f"{name}: random init, batch 2, {len(result[name])} outputs")
    torch.save(result, path)
    print(f"wrote {path}")


def compare(a: Path, b: Path, tol: float) -> int:
    before, after = torch.load(a), torch.load(b)
    worst = 0.0
    print(f"{'model':20s} {'output':44s} {'max |diff|':>11s} {'max |value|':>11s}")
    for model in before:
        for name, x in before[model].items():
            y = after[model].get(name)
            if y is None or y.shape != x.shape:
                print(f"{model:20s} {name:44s} missing or reshaped")
                worst = float("inf")
                continue
            finite = torch.isfinite(x)
            diff = (x - y).abs()[finite].max().item() if finite.any() else 0.0
            same_nonfinite = bool((x[~finite] == y[~finite]).all() or (x[~finite].isnan() & y[~finite].isnan()).all())
            worst = max(worst, diff if same_nonfinite else float("inf"))
            print(f"{model:20s} {name:44s} {diff:11.3e} {x[finite].abs().max().item() if finite.any() else 0:11.3e}")
    print(f"largest difference {worst:.3e} (tolerance {tol:g})")
    return 0 if worst <= tol else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dump", type=Path)
    ap.add_argument("--compare", type=Path, nargs=2)
    ap.add_argument("--presets", nargs="*", default=list(DEFAULT_PRESETS))
    ap.add_argument("--every", type=int, default=1, help="use every N-th val sample (default: all)")
    ap.add_argument("--tol", type=float, default=1e-5)
    ap.add_argument("--source", type=Path, help="checkout to import hpp from (default: this one)")
    ap.add_argument(
        "--data", default=os.environ.get("HPP_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    )
    args = ap.parse_args(argv)
    if args.dump:
        dump(args.dump, args.presets, args.every, args.data)
    if args.compare:
        return compare(*args.compare, args.tol)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

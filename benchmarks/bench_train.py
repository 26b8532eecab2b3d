"""Training throughput and peak memory per preset (issue 4).

Each preset runs in its own subprocess (so the peak resident memory is that preset's): a real
WOMD batch is built once, then ``--steps`` optimiser steps (forward, the paper's losses,
backward, AdamW) are timed after ``--warmup`` steps. CPU runs use ``--threads`` (default 2)
threads; ``--device cuda`` measures a GPU (peak from ``torch.cuda.max_memory_allocated``).

    python benchmarks/bench_train.py [--presets tiny womd_planning] [--batch-size 4] [--json out.json]

The child calls :func:`hpp.runtime.tune_allocator` as ``hpp train`` does (``--default-malloc``:
glibc's defaults); ``--source DIR`` measures another checkout (before/after in one session).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from _common import use_checkout_from_argv  # noqa: E402

SOURCE = use_checkout_from_argv(REPO)
PRESETS = ("tiny", "womd_small", "womd_planning", "carla", "womd_occflow", "womd_occflow_small", "nuscenes")


def _measure(
    preset_name: str, batch_size: int, steps: int, warmup: int, device: str, threads: int, default_malloc: bool
) -> dict:
    import torch

    allocator_tuned = False
    if not default_malloc:  # imported only here: an old checkout (--source) may not have it
        from hpp.runtime import tune_allocator

        allocator_tuned = tune_allocator()

    from hpp.data.batch import collate
    from hpp.data.dataset import ScenarioDataset
    from hpp.losses.hpp_loss import HPPLoss
    from hpp.presets import build_model, get_preset

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    preset = get_preset(preset_name)
    data = Path(os.environ.get("HPP_DATA", REPO.parent / "shared" / "data")) / "womd" / "scenarionet"
    dataset = ScenarioDataset([data], preset.data, split="train")
    batch = collate([dataset[i * 17 % len(dataset)] for i in range(batch_size)]).to(device)
    model = build_model(preset).to(device).train()
    criterion = HPPLoss(occupancy_frames=preset.data.occupancy_frames)  # as the trainer
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        criterion(model(batch), batch)["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()

    for _ in range(warmup):
        step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    times.sort()
    median = times[len(times) // 2]
    if device.startswith("cuda"):
        peak_mb = torch.cuda.max_memory_allocated() / 2**20
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB
    return {
        "samples_per_s": batch_size / median,
        "step_ms": 1000 * median,
        "batch_size": batch_size,
        "peak_mem_mb": peak_mb,
        "params": sum(p.numel() for p in model.parameters()),
        "device": device,
        "threads": threads,
        "allocator_tuned": allocator_tuned,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "womd_planning"], choices=PRESETS)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None, metavar="PATH")
    parser.add_argument("--default-malloc", action="store_true", help="leave glibc's allocator thresholds")
    parser.add_argument("--source", type=Path, help="checkout to import hpp from (default: this one)")
    parser.add_argument("--_child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args._child:
        result = _measure(
            args._child, args.batch_size, args.steps, args.warmup, args.device, args.threads, args.default_malloc
        )
        print(json.dumps(result))
        return 0
    results = {}
    for name in args.presets:
        cmd = [
            sys.executable,
            __file__,
            "--_child",
            name,
            "--batch-size",
            str(args.batch_size),
            "--steps",
            str(args.steps),
            "--warmup",
            str(args.warmup),
            "--threads",
            str(args.threads),
            "--device",
            args.device,
            *(["--default-malloc"] if args.default_malloc else []),
            *(["--source", str(args.source)] if args.source else []),
        ]
        done = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(SOURCE)})
        if done.returncode != 0:
            print(f"{name}: failed\n{done.stderr[-2000:]}", file=sys.stderr)
            continue
        results[name] = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"{'preset':<15}{'device':>8}{'batch':>7}{'samples/s':>12}{'step ms':>10}{'peak MB':>10}{'params':>12}")
    for name, r in results.items():
        print(
            f"{name:<15}{r['device']:>8}{r['batch_size']:>7}{r['samples_per_s']:>12.2f}{r['step_ms']:>10.0f}"
            f"{r['peak_mem_mb']:>10.0f}{r['params']:>12,}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

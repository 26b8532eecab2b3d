"""GPU check (a few minutes end to end): what the project does on a CUDA device.

1. ``womd_planning`` (the paper's full width) training steps in bf16 autocast on real WOMD
   batches: samples/s and peak memory (``torch.cuda.max_memory_allocated``).
2. ``hpp train --precision bf16-mixed --accelerator gpu`` for a few steps (the CLI path).
3. ``hpp eval`` of the shipped default checkpoint on the val split with ``--device cuda``.
4. One ``hpp simulate`` log-replay scenario with ``--device cuda``.

Without CUDA it says so and exits 0; nothing here is required by the tests.

    .venv/bin/python benchmarks/gpu_check.py [--steps 20] [--batch-size 8] [--out /tmp/gpu_check]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("HPP_DATA", REPO.parent / "shared" / "data"))


def train_steps(steps: int, batch_size: int, preset_name: str = "womd_planning") -> dict:
    """Timed bf16-autocast optimiser steps (forward, the paper's losses, backward, AdamW)."""
    import torch

    from hpp.data.batch import collate
    from hpp.data.dataset import ScenarioDataset
    from hpp.losses.hpp_loss import HPPLoss
    from hpp.presets import build_model, get_preset

    torch.manual_seed(0)
    preset = get_preset(preset_name)
    dataset = ScenarioDataset([DATA / "womd" / "scenarionet"], preset.data, split="train", every_agent_ego=True)
    batches = [
        collate([dataset[(i * batch_size + j) * 37 % len(dataset)] for j in range(batch_size)]).to("cuda")
        for i in range(4)
    ]
    model = build_model(preset).cuda().train()
    criterion = HPPLoss(occupancy_frames=preset.data.occupancy_frames)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step(batch) -> float:
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = criterion(model(batch), batch)["loss"]
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        optimizer.step()
        return float(loss)

    for batch in batches[:2]:  # warm-up (kernels, allocator)
        step(batch)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    losses = [step(batches[i % len(batches)]) for i in range(steps)]
    torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    if not all(map(lambda v: v == v, losses)):
        raise RuntimeError(f"non-finite bf16 training loss: {losses}")
    return {
        "preset": preset_name,
        "batch_size": batch_size,
        "steps": steps,
        "samples_per_s": steps * batch_size / seconds,
        "step_ms": 1000 * seconds / steps,
        "peak_mem_gib": torch.cuda.max_memory_allocated() / 2**30,
        "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
        "first_loss": losses[0],
        "last_loss": losses[-1],
    }


def timed(command: list[str]) -> dict:
    start = time.perf_counter()
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True)
    result = {
        "command": " ".join(command),
        "seconds": time.perf_counter() - start,
        "returncode": done.returncode,
        "tail": (done.stdout + done.stderr)[-1500:],
    }
    if done.returncode:
        print(result["tail"], file=sys.stderr)
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--out", default="/tmp/gpu_check", help="directory for the eval / simulate outputs")
    parser.add_argument("--json", default=None, metavar="PATH")
    args = parser.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; nothing to check (the project never requires one)")
        return 0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    hpp = [sys.executable, "-m", "hpp.cli"]
    report = {
        "device": torch.cuda.get_device_name(0),
        "torch": torch.__version__,
        "train_bf16": train_steps(args.steps, args.batch_size),
    }
    report["hpp_train_bf16_mixed"] = timed(
        hpp
        + [
            "train",
            "--preset",
            "womd_planning",
            "--data",
            str(DATA / "womd" / "scenarionet"),
            "--out",
            str(out / "train"),
            "--epochs",
            "1",
            "--max-steps",
            "10",
            "--batch-size",
            str(args.batch_size),
            "--accelerator",
            "gpu",
            "--precision",
            "bf16-mixed",
            "--max-val-samples",
            "16",
            "--anchor-samples",
            "200",
        ]
    )
    report["hpp_eval"] = timed(
        hpp
        + ["eval", "--data", str(DATA / "womd"), "--split", "val", "--device", "cuda", "--out", str(out / "eval.json")]
    )
    report["hpp_simulate"] = timed(
        hpp
        + [
            "simulate",
            "--sim",
            "log-replay",
            "--data",
            str(DATA / "womd"),
            "--max-scenarios",
            "1",
            "--device",
            "cuda",
            "--out",
            str(out / "simulate.json"),
            "--quiet",
        ]
    )
    t = report["train_bf16"]
    print(f"device: {report['device']} (torch {report['torch']})")
    print(
        f"| check | result |\n|---|---|\n"
        f"| womd_planning bf16 training ({t['params_m']:.1f} M params, batch {t['batch_size']}) | "
        f"{t['samples_per_s']:.1f} samples/s, {t['step_ms']:.0f} ms/step, peak {t['peak_mem_gib']:.2f} GiB, "
        f"loss {t['first_loss']:.2f} -> {t['last_loss']:.2f} |"
    )
    for key in ("hpp_train_bf16_mixed", "hpp_eval", "hpp_simulate"):
        r = report[key]
        print(f"| `{key}` | {'ok' if r['returncode'] == 0 else 'FAILED'} in {r['seconds']:.0f} s |")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0 if all(report[k]["returncode"] == 0 for k in ("hpp_train_bf16_mixed", "hpp_eval", "hpp_simulate")) else 1


if __name__ == "__main__":
    sys.exit(main())

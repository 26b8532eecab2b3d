"""Latency of the exported network, torch vs onnxruntime, and their parity on every val sample.

Torch is the eager network as :func:`hpp.inference.predict` runs it (``torch.inference_mode``,
:class:`hpp.export.DeployableHPP`, the same outputs as the graph); onnxruntime runs the
``hpp export`` ONNX file on its CPU execution provider (one inter-op thread, ``--threads``
intra-op threads; torch gets the same through ``torch.set_num_threads``). Inputs are real WOMD val
samples of the shared data (the first 1 / 8 of the val split, as ``hpp eval --split val`` reads
them). The two runtimes alternate in blocks of back-to-back calls (:func:`time_pair`), so that a
change in the load of a shared machine hits both alike; each row reports the medians and
``ort_over_torch`` = median onnxruntime / median torch latency (< 1: onnxruntime is faster).
With CUDA (``torch.cuda.is_available()``) the rows are repeated on the GPU, onnxruntime on its
CUDA execution provider where installed.

``--parity``: every val sample through both (batches of 8), the max |onnxruntime - torch| per
output over all of them (the issue's bar: 1e-4).

    .venv/bin/python benchmarks/bench_export.py --json docs/results/bench_export.json --parity
    .venv/bin/python benchmarks/bench_export.py --onnx OUT/model.onnx   # an existing export
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
from _common import cpu_model  # noqa: E402 (the script's folder is on sys.path)

sys.path.insert(0, str(ROOT))

from hpp.export import (  # noqa: E402
    CHECK_TOLERANCE,
    METADATA_FILE,
    DeployableHPP,
    batch_inputs,
    export_checkpoint_files,
    max_abs_diff,
    onnx_session,
    output_names,
    read_onnx_metadata,
)
from hpp.inference import load_checkpoint  # noqa: E402


def val_loader(data: list[str], data_cfg, batch_size: int):
    from torch.utils.data import DataLoader

    from hpp.data.batch import collate
    from hpp.data.store_dataset import open_dataset

    dataset = open_dataset(data, data_cfg, split="val")
    return dataset, DataLoader(dataset, batch_size=batch_size, collate_fn=collate, num_workers=0)


def numpy_inputs(inputs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in inputs.items()}


def time_pair(torch_fn, ort_fn, reps: int, warmup: int, rounds: int = 4) -> tuple[list[float], list[float]]:
    """Timings (seconds) of the two callables after ``warmup`` calls of each: ``rounds`` rounds,
    each ``reps / rounds`` torch calls then as many onnxruntime calls. Back-to-back calls within
    a block (as a planner calls it; each runtime's worker threads spin-wait between calls), the
    blocks interleaved so that a change in the machine's load hits both alike."""
    for _ in range(warmup):
        torch_fn()
        ort_fn()
    per_block = max(1, reps // rounds)
    torch_times, ort_times = [], []
    for _ in range(rounds):
        for fn, times in ((torch_fn, torch_times), (ort_fn, ort_times)):
            for _ in range(per_block):
                start = time.perf_counter()
                fn()
                times.append(time.perf_counter() - start)
    return torch_times, ort_times


def latency_rows(
    model, onnx_path: Path, batches: dict[int, dict[str, torch.Tensor]], threads: list[int], reps, warmup, device
):
    import onnxruntime as ort

    wrapper = DeployableHPP(model.to(device)).eval()
    providers = ["CPUExecutionProvider"]
    if device.startswith("cuda"):
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            return [], "onnxruntime has no CUDAExecutionProvider (install onnxruntime-gpu)"
        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
    rows = []
    for n_threads in threads:
        torch.set_num_threads(n_threads)
        session = onnx_session(onnx_path, threads=n_threads, providers=providers)
        for batch_size, inputs in batches.items():
            on_device = {k: v.to(device) for k, v in inputs.items()}
            feeds = numpy_inputs(inputs)

            def run_torch():
                with torch.inference_mode():
                    wrapper(on_device)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()

            def run_ort():
                session.run(None, feeds)

            torch_times, ort_times = time_pair(run_torch, run_ort, reps, warmup)
            torch_ms, ort_ms = 1e3 * statistics.median(torch_times), 1e3 * statistics.median(ort_times)
            rows.append(
                {
                    "device": device,
                    "threads": n_threads,
                    "batch": batch_size,
                    "torch_ms": round(torch_ms, 2),
                    "ort_ms": round(ort_ms, 2),
                    "ort_over_torch": round(ort_ms / torch_ms, 3),
                    "torch_ms_min": round(1e3 * min(torch_times), 2),
                    "ort_ms_min": round(1e3 * min(ort_times), 2),
                    "reps": reps,
                }
            )
            ratio = ort_ms / torch_ms
            print(
                f"{device:>5} {n_threads:>7} {batch_size:>5} {torch_ms:>10.1f} {ort_ms:>10.1f} {ratio:>8.3f}",
                flush=True,
            )
    return rows, None


def parity_all(model, onnx_path: Path, loader, names) -> dict:
    """Max |onnxruntime - torch| per output over every sample the loader yields."""
    session = onnx_session(onnx_path, threads=torch.get_num_threads())
    wrapper = DeployableHPP(model.cpu()).eval()
    worst = {name: 0.0 for name in names}
    samples = 0
    for batch in loader:
        inputs = batch_inputs(batch)
        with torch.inference_mode():
            reference = wrapper(inputs)
        got = dict(zip(names, session.run(None, numpy_inputs(inputs))))
        for name, diff in max_abs_diff(reference, got).items():
            worst[name] = diff if not diff <= worst[name] else worst[name]  # NaN (a NaN mismatch) sticks
        samples += inputs["agent_history"].shape[0]
    overall = max(worst.values())
    return {
        "samples": samples,
        "max_abs_diff": worst,
        "max_abs_diff_overall": overall,
        "tolerance": CHECK_TOLERANCE,
        "within_tolerance": bool(overall <= CHECK_TOLERANCE),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--onnx", default=None, help="an existing `hpp export` model.onnx of that checkpoint")
    parser.add_argument(
        "--data",
        nargs="+",
        default=[str(Path(os.environ.get("HPP_DATA", ROOT.parent / "shared" / "data")) / "womd")],
        help="scenario files / directories (their val split is used)",
    )
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--parity", action="store_true", help="also compare outputs on every val sample")
    parser.add_argument("--json", default=None, metavar="OUT")
    args = parser.parse_args(argv)

    import onnxruntime as ort

    load_start = os.getloadavg()
    model, preset = load_checkpoint(args.checkpoint)
    export_seconds = None
    with tempfile.TemporaryDirectory(prefix="hpp_bench_export_") as tmp:
        if args.onnx is None:
            print("exporting the checkpoint (a few minutes) ...", file=sys.stderr, flush=True)
            result = export_checkpoint_files(args.checkpoint, tmp)
            onnx_path, export_seconds = result.onnx, result.seconds
        else:
            onnx_path = Path(args.onnx)
            beside = onnx_path.with_name(METADATA_FILE)
            if beside.exists():  # the export's own timing, from `hpp export`'s metadata.json
                export_seconds = json.loads(beside.read_text()).get("export_seconds")
            exported_preset = read_onnx_metadata(onnx_path).get("hpp.preset")
            if exported_preset != preset.name:
                print(f"bench_export: {onnx_path} is preset {exported_preset!r}, not {preset.name!r}", file=sys.stderr)
                return 2
        names = output_names(preset.model)
        dataset, loader = val_loader(args.data, preset.data, max(args.batch_sizes))
        first = next(iter(loader))
        full = batch_inputs(first)
        if full["agent_history"].shape[0] < max(args.batch_sizes):
            print(f"bench_export: only {full['agent_history'].shape[0]} val samples", file=sys.stderr)
            return 2
        batches = {b: {k: v[:b].contiguous() for k, v in full.items()} for b in args.batch_sizes}

        print(f"{'device':>5} {'threads':>7} {'batch':>5} {'torch ms':>10} {'ort ms':>10} {'ort/torch':>8}")
        rows, _ = latency_rows(model, onnx_path, batches, args.threads, args.reps, args.warmup, "cpu")
        cuda_note = "torch.cuda is not available: CPU only"
        if torch.cuda.is_available():
            cuda_rows, cuda_note = latency_rows(
                model, onnx_path, batches, args.threads[:1], args.reps, args.warmup, "cuda"
            )
            rows += cuda_rows
            cuda_note = cuda_note or f"CUDA: {torch.cuda.get_device_name()}"
            model = model.cpu()

        parity = None
        if args.parity:
            # One thread: on a loaded 2-core machine two torch threads wait on each other (see the note).
            torch.set_num_threads(min(args.threads))
            parity = parity_all(model, onnx_path, loader, names)
            print(
                f"parity over {parity['samples']} val samples: max |ort - torch| {parity['max_abs_diff_overall']:.3g} "
                f"(tolerance {CHECK_TOLERANCE:g}); per output: "
                + ", ".join(f"{k} {v:.3g}" for k, v in parity["max_abs_diff"].items())
            )

    report = {
        "what": "latency of the hpp export: torch eager (inference_mode) vs onnxruntime CPU EP, same process, "
        "interleaved blocks of back-to-back calls; medians (and minima) of reps after warm-up",
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "note": "shared machine: the 2 cores also run other jobs (a background training run, other agents' "
        "tests; load_average_start_end), so absolute times are noisy and slower than on an idle machine; "
        "compare the ratios of one row (both runtimes measured in interleaved blocks under the same load). "
        "With 2 threads on 2 busy cores torch's intra-op threads wait on each other at every op (its "
        "forward is thousands of small ops), so the 2-thread torch rows mostly measure that contention; "
        "onnxruntime suffers less from it",
        "load_average_start_end": [list(load_start), list(os.getloadavg())],
        "preset": preset.name,
        "checkpoint": str(args.checkpoint or "hpp/assets/hpp_womd_small.pt (default)"),
        "torch": torch.__version__,
        "onnxruntime": ort.__version__,
        "inputs": f"first {max(args.batch_sizes)} samples of the val split of {args.data} ({len(dataset)} samples)",
        "onnx": "exported by this run (hpp export defaults)" if args.onnx is None else str(args.onnx),
        "export_seconds": export_seconds,
        "cuda": cuda_note,
        "rows": rows,
        "parity": parity,
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    if parity is not None and not parity["within_tolerance"]:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

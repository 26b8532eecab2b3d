"""Benchmark of the HPP network per preset (CPU, 2 threads by default; CUDA too when present).

For each preset and batch size: forward latency (median of ``--reps`` after warm-up, eval mode,
``torch.inference_mode``), FLOPs (``torch.utils.flop_counter``: matmuls, convolutions and the
attention kernels' two matmuls, the CPU flash kernel included), the achieved GFLOP/s and its
fraction of the machine's ceiling (a 2048^2 fp32 matmul measured by the same script), parameter
count, peak memory (CPU: peak RSS increase over the pre-forward RSS during the first forward,
sampled every 1 ms; CUDA: ``max_memory_allocated``) and a per-module breakdown (latency from
forward hooks, FLOPs from the counter's module tree).

Two more columns say where the rest of the time goes: ``gemm ms``, the forward's matmul-type
calls replayed alone (:func:`gemm_replay_ms`), and ``gemm%``, the fraction of the ceiling those
calls reach by themselves, an upper bound for the whole forward with its shapes.

Inputs are random batches of the preset's shapes (``tests/helpers/model.py``): the network's
cost does not depend on the values. On a shared machine the speed drifts during a run, so the
ceiling is measured again right before each row (``ceil%``) and, for ``pair%``, right before
each of ``--reps`` further forwards (the median of the per-pair fractions: the steadiest of the
three). The process uses :func:`hpp.runtime.tune_allocator` as ``hpp`` does (``--default-malloc``
: glibc's defaults); ``--source DIR`` benchmarks another checkout (before/after in one session).

    .venv/bin/python benchmarks/bench_model.py --json /tmp/bench_model.json
    .venv/bin/python benchmarks/bench_model.py --presets womd_planning --batch-sizes 1
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode, register_flop_formula, sdpa_flop_count

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import cpu_model, use_checkout_from_argv  # noqa: E402

SOURCE = use_checkout_from_argv(ROOT)
sys.path.append(str(ROOT))  # tests.helpers of this checkout

from hpp.config import get_data_config  # noqa: E402
from hpp.model import HPP, MODEL_INPUTS, get_model_config  # noqa: E402
from tests.helpers.model import random_batch  # noqa: E402

PRESETS = ("womd_planning", "carla", "nuscenes", "womd_occflow", "womd_occflow_small", "womd_small", "tiny")


def matmul_ceiling(device: str = "cpu", reps: int = 10, dtype=torch.float32) -> tuple[float, float]:
    """GFLOP/s of a 2048^2 matmul: ``(median, best)`` over ``reps`` timed runs."""
    n = 2048
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    for _ in range(3):
        a @ b
    _sync(device)
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        _sync(device)
        times.append(time.perf_counter() - t)
    flop = 2 * n**3 / 1e9
    return flop / statistics.median(times), flop / min(times)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _release_free_heap() -> None:
    """Give memory freed by earlier rows back to the OS (glibc ``malloc_trim``), so that the next
    forward's RSS increase measures what it allocates rather than what the heap already holds."""
    import gc

    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: the measurement is a lower bound
        pass


class _PeakRSS:
    def __enter__(self):
        _release_free_heap()
        self.base = _rss_bytes()
        self.peak = self.base
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_bytes())
            time.sleep(0.001)

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss_bytes())


def _breakdown_modules(model: HPP):
    """Modules whose forward is called, grouped by top-level name (GTFormer is driven level by
    level, so its sub-modules and ModuleList elements are used)."""
    mods = {}
    for name, child in model.named_children():
        if name == "gtformer":
            for cname, c in child.named_children():
                if isinstance(c, torch.nn.ModuleList):
                    for i, e in enumerate(c):
                        mods[f"gtformer.{cname}.{i}"] = e
                else:
                    mods[f"gtformer.{cname}"] = c
        else:
            mods[name] = child
    return mods


def module_times(model: HPP, inputs, device: str, reps: int = 3) -> dict[str, float]:
    """Median per-module forward time (ms) from pre/post forward hooks (top-level modules)."""
    acc: dict[str, list[float]] = defaultdict(list)
    handles = []
    start: dict[str, float] = {}

    def group(name: str) -> str:
        return "gtformer" if name.startswith("gtformer.") else name

    for name, mod in _breakdown_modules(model).items():

        def pre(_m, _i, name=name):
            _sync(device)
            start[name] = time.perf_counter()

        def post(_m, _i, _o, name=name):
            _sync(device)
            cur[group(name)] += time.perf_counter() - start[name]

        handles.append(mod.register_forward_pre_hook(pre))
        handles.append(mod.register_forward_hook(post))
    try:
        for _ in range(reps):
            cur: dict[str, float] = defaultdict(float)
            with torch.inference_mode():
                model(inputs)
            for k, v in cur.items():
                acc[k].append(v * 1000)
    finally:
        for h in handles:
            h.remove()
    return {k: statistics.median(v) for k, v in acc.items()}


def module_flops(model: HPP, inputs) -> tuple[int, dict[str, float]]:
    counter = FlopCounterMode(display=False, depth=5)
    with torch.inference_mode(), counter:
        model(inputs)
    total = counter.get_total_flops()
    counts = {
        name.split(".", 1)[1]: sum(ops.values()) for name, ops in counter.get_flop_counts().items() if "." in name
    }
    per: dict[str, float] = defaultdict(float)
    for fq in _breakdown_modules(model):
        per[fq.split(".")[0]] += counts.get(fq, 0) / 1e9
    return total, dict(per)


#: The matmul-type ops (what the FLOP count is made of) as a dispatch mode sees them, replayed
#: alone by :func:`gemm_replay_ms`.
_GEMM_OPS = (
    "aten.linear.default",
    "aten.matmul.default",
    "aten.einsum.default",
    "aten.addmm.default",
    "aten.mm.default",
    "aten.bmm.default",
    "aten.conv2d.default",
    "aten.convolution.default",
    "aten.scaled_dot_product_attention.default",
)


@register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
def _sdpa_cpu_flop(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """The CPU flash-attention kernel's FLOPs (``torch.utils.flop_counter`` counts only the
    CUDA kernels': without this the attention's two matmuls were missing from the count)."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


def gemm_replay_ms(model: HPP, inputs, reps: int = 3) -> float:
    """Milliseconds the forward's matmul-type ops (linear, einsum, conv, attention) take on
    their own: each call's arguments are recorded during one forward and the calls replayed
    back to back. ``FLOPs / this`` is what the network's own GEMM shapes reach (small matmuls
    stay below the 2048^2 ceiling however little else runs); ``latency - this`` is the time of
    everything else (element-wise ops, copies, reductions, dispatch)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    calls = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if str(func) in _GEMM_OPS:
                calls.append((func, args, kwargs or {}))
            return func(*args, **(kwargs or {}))

    with torch.inference_mode(), Record():
        model(inputs)
    times = []
    with torch.inference_mode():
        for _ in range(reps + 1):
            start = time.perf_counter()
            for func, args, kwargs in calls:
                func(*args, **kwargs)
            times.append(time.perf_counter() - start)
    return statistics.median(times[1:]) * 1000


def bench_one(
    preset: str, batch_size: int, reps: int, device: str = "cpu", autocast: bool = False, breakdown: bool = True
) -> dict:
    dc = get_data_config(preset)
    cfg = get_model_config(preset, dc)
    torch.manual_seed(0)
    model = HPP(cfg).eval().to(device)
    batch = random_batch(dc, batch_size, seed=0).to(device)
    inputs = {k: getattr(batch, k) for k in MODEL_INPUTS}
    params = sum(p.numel() for p in model.parameters())
    ctx = (
        torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16)
        if autocast
        else torch.autocast(device_type="cpu", enabled=False)
    )
    with ctx:
        if device == "cpu":
            # The first forward: later ones reuse memory the allocator already holds, so their
            # RSS barely moves.
            with torch.inference_mode(), _PeakRSS() as rss:
                model(inputs)
            peak_mb = (rss.peak - rss.base) / 2**20
        flops, per_flops = module_flops(model, inputs)
        with torch.inference_mode():
            for _ in range(2):
                model(inputs)
            _sync(device)
            times = []
            if device != "cpu":
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
                model(inputs)
                _sync(device)
                peak_mb = (torch.cuda.max_memory_allocated() - base) / 2**20
            faults_before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            for _ in range(reps):
                t = time.perf_counter()
                model(inputs)
                _sync(device)
                times.append(time.perf_counter() - t)
            faults_per_forward = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults_before) / reps
            # Ceiling and forward in pairs: the machine's speed drifts (turbo, neighbours on a
            # shared host: the 2-thread ceiling moved 126-182 GFLOP/s within one run), so each
            # forward is compared with a ceiling measured right before it.
            pair_fractions = []
            if device == "cpu":
                for _ in range(reps):
                    ceiling = matmul_ceiling(reps=1)[0]
                    t = time.perf_counter()
                    model(inputs)
                    pair_fractions.append(flops / 1e9 / (time.perf_counter() - t) / ceiling)
        per_ms = module_times(model, inputs, device) if breakdown else {}
    gemm_ms = gemm_replay_ms(model, inputs) if device == "cpu" else float("nan")
    lat = statistics.median(times)
    return {
        "latency_ms": lat * 1000,
        "latency_min_ms": min(times) * 1000,
        "gflop": flops / 1e9,
        "gflops": flops / lat / 1e9,
        "params": params,
        "peak_mem_mb": peak_mb,
        "gemm_replay_ms": gemm_ms,
        "minor_page_faults_per_forward": faults_per_forward,
        "fraction_of_ceiling_paired": statistics.median(pair_fractions) if pair_fractions else float("nan"),
        "modules": {
            k: {"ms": per_ms.get(k, float("nan")), "gflop": per_flops.get(k, 0.0)}
            for k in sorted(set(per_ms) | set(per_flops))
        },
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=list(PRESETS))
    ap.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 8])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--source", type=Path, help="checkout to import hpp from (default: this one)")
    ap.add_argument("--no-cuda", action="store_true")
    ap.add_argument(
        "--default-malloc", action="store_true", help="leave glibc's allocator thresholds (hpp.runtime.tune_allocator)"
    )
    args = ap.parse_args(argv)
    allocator_tuned = False
    if not args.default_malloc:  # imported only here: an old checkout (--source) may not have it
        from hpp.runtime import tune_allocator

        allocator_tuned = tune_allocator()
    torch.set_num_threads(args.threads)
    ceiling, ceiling_best = matmul_ceiling()
    result: dict = {
        "ceiling_gflops": ceiling,
        "ceiling_gflops_best": ceiling_best,
        "threads": args.threads,
        "load_average_at_start": os.getloadavg(),
        "allocator_tuned": allocator_tuned,
        "source": str(SOURCE),
        "cpu": cpu_model(),
        "torch": torch.__version__,
    }
    print(
        f"CPU ({args.threads} threads) 2048^2 fp32 matmul ceiling: {ceiling:.1f} GFLOP/s (best rep "
        f"{ceiling_best:.1f}); load average {os.getloadavg()}"
    )
    hdr = (
        f"{'preset':14s} {'B':>2s} {'ms':>8s} {'min ms':>8s} {'GFLOP':>7s} {'GFLOP/s':>8s} {'ceil':>6s} "
        f"{'ceil%':>6s} {'best%':>6s} {'pair%':>6s} {'gemm ms':>8s} {'gemm%':>6s} {'params':>9s} {'peakMB':>7s}"
    )
    print(hdr)
    for preset in args.presets:
        result[preset] = {}
        for bs in args.batch_sizes:
            row_ceiling, row_ceiling_best = matmul_ceiling()
            r = bench_one(preset, bs, args.reps)
            r["ceiling_gflops"] = row_ceiling
            r["fraction_of_ceiling"] = r["gflops"] / row_ceiling
            r["fraction_of_ceiling_best"] = r["gflop"] / (r["latency_min_ms"] / 1000) / row_ceiling_best
            r["gemm_fraction_of_ceiling"] = r["gflop"] / (r["gemm_replay_ms"] / 1000) / row_ceiling
            result[preset][f"batch{bs}"] = r
            print(
                f"{preset:14s} {bs:2d} {r['latency_ms']:8.1f} {r['latency_min_ms']:8.1f} {r['gflop']:7.2f} "
                f"{r['gflops']:8.1f} {row_ceiling:6.1f} {100 * r['fraction_of_ceiling']:5.1f}% "
                f"{100 * r['fraction_of_ceiling_best']:5.1f}% {100 * r['fraction_of_ceiling_paired']:5.1f}% "
                f"{r['gemm_replay_ms']:8.1f} "
                f"{100 * r['gemm_fraction_of_ceiling']:5.1f}% {r['params'] / 1e6:8.2f}M {r['peak_mem_mb']:7.0f}"
            )
            for mod, v in r["modules"].items():
                print(f"    {mod:24s} {v['ms']:8.1f} ms {v['gflop']:7.2f} GFLOP")
            sys.stdout.flush()
    if torch.cuda.is_available() and not args.no_cuda:
        cuda: dict = {
            "device": torch.cuda.get_device_name(0),
            "ceiling_gflops_fp32": matmul_ceiling("cuda", 50)[0],
            "ceiling_gflops_bf16": matmul_ceiling("cuda", 50, torch.bfloat16)[0],
        }
        print(
            f"CUDA {cuda['device']}: ceiling fp32 {cuda['ceiling_gflops_fp32']:.0f}, "
            f"bf16 {cuda['ceiling_gflops_bf16']:.0f} GFLOP/s"
        )
        for preset in args.presets:
            cuda[preset] = {}
            for bs in args.batch_sizes:
                for mode, ac in (("fp32", False), ("bf16", True)):
                    r = bench_one(preset, bs, max(args.reps, 20), "cuda", ac, breakdown=False)
                    ceil = cuda["ceiling_gflops_bf16" if ac else "ceiling_gflops_fp32"]
                    r["fraction_of_ceiling"] = r["gflops"] / ceil
                    r.pop("modules")
                    cuda[preset][f"batch{bs}_{mode}"] = r
                    print(
                        f"cuda {mode} {preset:14s} {bs:2d} {r['latency_ms']:8.2f} ms "
                        f"{r['gflops']:9.0f} GFLOP/s {100 * r['fraction_of_ceiling']:5.1f}% "
                        f"{r['peak_mem_mb']:7.0f} MB"
                    )
        result["cuda"] = cuda
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

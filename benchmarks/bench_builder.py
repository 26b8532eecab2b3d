"""Vector-sample throughput: :func:`hpp.data.builder.build_vector_samples` against the reference
:func:`hpp.data.features.build_sample_with_info` (``rasters=False``), one thread.

    .venv/bin/python benchmarks/bench_builder.py [--preset womd_planning] [--max-scenarios N]
        [--repeats 1] [--profile 25] [--json PATH]

Pairs: ``sample_indices(scenario, cfg, every_agent_ego=True)`` of the shared WOMD ScenarioNet
pickles (the training sampling, ~1,090 samples per 9 s scenario). Every mode starts each scenario
with *cold* per-scenario caches (a fresh copy of the scenario object, so the map pieces, lane
graph and the builder's indices are rebuilt and timed); reading the files and choosing the pairs
are not timed. Modes:

* ``reference``: ``build_sample_with_info(..., rasters=False)`` pair by pair (its caches warm
  after the first pair of a scenario), as a DataLoader built samples before;
* ``reference_no_zero_grids``: the same with the all-zero raster arrays it allocates for every
  sample taken from one preallocated set (the reference's vector work alone);
* ``per_scenario``: one ``build_vector_samples`` call with all pairs of a scenario;
* ``per_step``: one call per current step (all egos of one step together).

``--profile N`` prints the N most expensive functions (cProfile, cumulative) of the builder's
``per_scenario`` run. ``--json PATH`` writes ``{"<mode>": {"samples_per_s": ..., ...}, ...}``.
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import dataclasses
import json
import os
import pstats
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _common import cpu_model  # noqa: E402 (the script's folder is on sys.path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.environ.get("HPP_DATA", str(REPO.parent / "shared" / "data")))
    parser.add_argument("--preset", default="womd_planning")
    parser.add_argument("--max-scenarios", type=int, default=None, help="default: every WOMD pickle")
    parser.add_argument(
        "--modes",
        nargs="+",
        default=["reference", "reference_no_zero_grids", "per_scenario", "per_step"],
        choices=["reference", "reference_no_zero_grids", "per_scenario", "per_step"],
    )
    parser.add_argument("--repeats", type=int, default=1, help="best of N runs per mode")
    parser.add_argument("--chunk", type=int, default=None, help="build_vector_samples' chunk (default: its own)")
    parser.add_argument("--profile", type=int, default=0, metavar="N")
    parser.add_argument("--json", default=None, metavar="PATH")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from hpp.config import DATA_PRESETS
    from hpp.data import features
    from hpp.data.builder import build_vector_samples
    from hpp.data.readers import iter_scenario_files, read_scenarios
    from hpp.data.sampling import sample_indices

    cfg = DATA_PRESETS[args.preset]
    files = list(iter_scenario_files([Path(args.data) / "womd" / "scenarionet"]))
    scenarios = [s for path in files for s in read_scenarios(path)]
    jobs = [(s, sample_indices(s, cfg, every_agent_ego=True)) for s in scenarios]
    jobs = [(s, p) for s, p in jobs if p][: args.max_scenarios]
    num_samples = sum(len(p) for _, p in jobs)

    def fresh(scenario):  # a new object: its per-scenario caches start cold
        return dataclasses.replace(scenario)

    def run_reference() -> None:
        for scenario, pairs in jobs:
            scenario = fresh(scenario)
            for c, e in pairs:
                features.build_sample_with_info(scenario, c, e, cfg, rasters=False)

    chunk = {} if args.chunk is None else {"chunk": args.chunk}

    def run_per_scenario() -> None:
        for scenario, pairs in jobs:
            build_vector_samples(fresh(scenario), pairs, cfg, **chunk)

    def run_per_step() -> None:
        for scenario, pairs in jobs:
            scenario = fresh(scenario)
            by_step: dict[int, list[tuple[int, int]]] = collections.defaultdict(list)
            for c, e in pairs:
                by_step[c].append((c, e))
            for step_pairs in by_step.values():
                build_vector_samples(scenario, step_pairs, cfg, **chunk)

    zero = features.zero_rasters(cfg)

    def run_reference_shared_zeros() -> None:
        original = features.zero_rasters
        features.zero_rasters = lambda _cfg: zero
        try:
            run_reference()
        finally:
            features.zero_rasters = original

    runners = {
        "reference": run_reference,
        "reference_no_zero_grids": run_reference_shared_zeros,
        "per_scenario": run_per_scenario,
        "per_step": run_per_step,
    }
    results: dict[str, dict] = {}
    for mode in args.modes:
        wall = cpu = float("inf")
        for _ in range(max(1, args.repeats)):
            t0, c0 = time.perf_counter(), time.process_time()
            runners[mode]()
            wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
        results[mode] = {
            "samples_per_s": num_samples / wall,
            "samples_per_cpu_s": num_samples / cpu,
            "seconds": wall,
            "cpu_seconds": cpu,
            "ms_per_sample": 1e3 * wall / num_samples,
        }
    base = results.get("reference", {})
    for r in results.values():
        r["speedup_vs_reference"] = r["samples_per_s"] / base["samples_per_s"] if base else None
        r["cpu_speedup_vs_reference"] = r["samples_per_cpu_s"] / base["samples_per_cpu_s"] if base else None
    meta = {
        "preset": args.preset,
        "scenarios": len(jobs),
        "samples": num_samples,
        "samples_per_scenario": num_samples / max(1, len(jobs)),
        "cpu": cpu_model(),
        "threads": 1,
    }

    print(
        f"preset {args.preset}: {len(jobs)} scenarios, {num_samples} every-agent-ego samples, cold caches per scenario"
    )
    print(f"CPU: {meta['cpu']}, 1 thread")
    header = f"{'mode':<26}{'samples/s':>11}{'ms/sample':>11}{'wall s':>9}{'speed-up':>10}"
    print(header + f"{'samples/cpu-s':>15}{'speed-up':>10}")
    for mode, r in results.items():
        speed = f"{r['speedup_vs_reference']:.2f}x" if r["speedup_vs_reference"] else "-"
        cpu_speed = f"{r['cpu_speedup_vs_reference']:.2f}x" if r["cpu_speedup_vs_reference"] else "-"
        print(
            f"{mode:<26}{r['samples_per_s']:>11.0f}{r['ms_per_sample']:>11.3f}{r['seconds']:>9.2f}{speed:>10}"
            f"{r['samples_per_cpu_s']:>15.0f}{cpu_speed:>10}"
        )
    print("(samples/s: wall clock; samples/cpu-s: this process's CPU time, less sensitive to other load)")
    if args.profile:
        profiler = cProfile.Profile(time.process_time)  # CPU time: other load does not count
        profiler.enable()
        run_per_scenario()
        profiler.disable()
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(args.profile)
    if args.json:
        Path(args.json).write_text(json.dumps({"meta": meta, **results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

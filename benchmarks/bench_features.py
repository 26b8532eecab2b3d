"""Feature-building throughput: samples/s on one core, per preset, on the shared WOMD pickles.

    .venv/bin/python benchmarks/bench_features.py [--presets womd_planning tiny] [--max-samples 300]
        [--no-rasters] [--json PATH]

Single process, ``torch.set_num_threads(1)`` (and 1-thread BLAS). Scenarios are read first (not
timed; reading is reported separately as ``read_s_per_scenario``); timed is ``build_sample`` for
the samples ``sample_indices`` gives (in file order, at most ``--max-samples``), *including* the
per-scenario map/lane-graph preprocessing that the first sample of each scenario pays, and all
BEV rasters and occupancy/flow frames unless ``--no-rasters``. ``--json PATH`` writes
``{"<preset>": {"samples_per_s_per_core": float, ...}}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.environ.get("HPP_DATA", str(REPO.parent / "shared" / "data")))
    parser.add_argument("--presets", nargs="+", default=None, help="default: all presets")
    parser.add_argument("--max-samples", type=int, default=300)
    parser.add_argument("--no-rasters", action="store_true", help="vector features only")
    parser.add_argument("--json", default=None, metavar="PATH")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from hpp.config import DATA_PRESETS
    from hpp.data.features import build_sample_with_info
    from hpp.data.readers import iter_scenario_files, read_scenarios
    from hpp.data.route import ROUTE_SOURCE_COUNTS, route_source_counts
    from hpp.data.sampling import sample_indices
    from hpp.errors import DataError

    files = list(iter_scenario_files([Path(args.data) / "womd" / "scenarionet"]))
    t0 = time.perf_counter()
    scenarios = []
    for path in files:
        try:
            scenarios.extend(read_scenarios(path))
        except DataError as error:
            print(f"skip {path}: {error}", file=sys.stderr)
    read_s = (time.perf_counter() - t0) / max(1, len(scenarios))

    results: dict[str, dict[str, float | int | bool | dict]] = {}
    for name in args.presets or list(DATA_PRESETS):
        cfg = DATA_PRESETS[name]
        # Fresh scenario objects per preset so the per-scenario caches are rebuilt (and timed).
        fresh = [s.__class__(**{f: getattr(s, f) for f in s.__dataclass_fields__}) for s in scenarios]
        jobs = [(s, c, e) for s in fresh for c, e in sample_indices(s, cfg)]
        # Spread the budget over scenarios: every k-th job, so many scenarios (and caches) count.
        step = max(1, len(jobs) // args.max_samples)
        jobs = jobs[::step][: args.max_samples]
        ROUTE_SOURCE_COUNTS.clear()
        t0 = time.perf_counter()
        for scenario, c, e in jobs:
            build_sample_with_info(scenario, c, e, cfg, rasters=not args.no_rasters)
        elapsed = time.perf_counter() - t0
        rate = len(jobs) / elapsed if elapsed > 0 else 0.0
        results[name] = {
            "samples_per_s_per_core": rate,
            "samples": len(jobs),
            "scenarios": len({id(j[0]) for j in jobs}),
            "seconds": elapsed,
            "rasters": not args.no_rasters,
            "read_s_per_scenario": read_s,
            "route_sources": route_source_counts(),
        }

    print(f"{'preset':<16}{'samples':>9}{'scenarios':>11}{'samples/s/core':>17}  rasters  route sources")
    for name, r in results.items():
        print(
            f"{name:<16}{r['samples']:>9}{r['scenarios']:>11}{r['samples_per_s_per_core']:>17.1f}  "
            f"{'yes' if r['rasters'] else 'no ':<7}  {r['route_sources']}"
        )
    print(f"(reading: {read_s * 1e3:.1f} ms per scenario, not included)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Rasters drawn in torch after collation (hpp.data.raster_torch) beside the numpy rasteriser.

    .venv/bin/python benchmarks/bench_raster_torch.py [--json OUT] [--repeats 7] [--agreement]
        [--agreement-samples 4]

One process, one thread (``torch.set_num_threads(1)``, 1-thread BLAS), on the shared WOMD
ScenarioNet pickles. Per configuration (``womd_planning`` batch 8, ``womd_occflow_small`` batch 4;
the batch = the canonical sample of the first B scenarios in file order):

* ``numpy_ms_per_batch``: :func:`hpp.data.raster.rasterize_sample` of the B samples (what the
  workers do today); ``numpy_stack_ms_per_batch``: stacking those grids into batch tensors (what
  today's collate adds, in the workers too);
* ``raster_ms_per_batch``: :func:`hpp.data.raster_torch.rasterize_batch` of the collated batch on
  the CPU (``raster_ms_per_batch_cuda`` too when CUDA is present; ``speedup_cpu``: numpy / torch,
  ``speedup_cpu_with_stack``: numpy and stacking / torch); ``collate_ms_per_batch``;
* ``worker_ms_per_sample``: :func:`~hpp.data.raster_torch.raster_inputs_many` over every
  every-agent-ego sample of each of the first 40 scenarios (one call per scenario, its map
  preparation cached: it is paid once per scenario, ``worker_first_call_ms_per_scenario``), CPU
  time per sample; ``worker_single_ms_per_sample``: one :func:`raster_inputs` call per sample;
* ``bytes_per_sample``: :attr:`RasterInputs.nbytes` (mean, max) and pickled, beside the numpy
  grids' bytes; ``batch_bytes``: the collated :class:`RasterInputsBatch`.

Times are the minimum over ``--repeats`` (interleaved, so load on a shared machine hits both
paths alike), wall clock except ``worker_*`` (process CPU time). ``--agreement`` adds, per preset
(``womd_planning``, ``womd_small``, ``womd_occflow_small``, ``tiny``), the fraction of identical
cells per field and the flow's max abs error over every shared scenario (WOMD pickles and
TFRecords, nuScenes, AV2): the canonical sample and up to ``--agreement-samples`` every-agent-ego
samples each.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CONFIGS = (("womd_planning", 8), ("womd_occflow_small", 4))
from _common import cpu_model  # noqa: E402 (the script's folder is on sys.path)

AGREEMENT_PRESETS = ("womd_planning", "womd_small", "womd_occflow_small", "tiny")


def sample_args(scenario, t, ego, cfg):
    from hpp.data.features import select_agents
    from hpp.data.geometry import ego_pose_of

    return scenario, int(t), ego_pose_of(scenario, t, ego), select_agents(scenario, t, ego, cfg.num_agents)[0]


def many_args(scenario, picked, cfg):
    import numpy as np

    args = [sample_args(scenario, t, ego, cfg) for t, ego in picked]
    return np.array([a[1] for a in args]), np.stack([a[2] for a in args]), np.stack([a[3] for a in args])


def timing(scenarios, name: str, batch_size: int, repeats: int) -> dict:
    import numpy as np
    import torch

    from hpp.config import get_data_config
    from hpp.data.raster import rasterize_sample
    from hpp.data.raster_torch import collate_raster_inputs, raster_inputs, raster_inputs_many, rasterize_batch
    from hpp.data.sampling import sample_indices

    cfg = get_data_config(name)
    with_samples = [s for s in scenarios if sample_indices(s, cfg)]
    batch_args = [sample_args(s, *sample_indices(s, cfg)[0], cfg) for s in with_samples[:batch_size]]
    inputs = [raster_inputs(*a, cfg) for a in batch_args]
    batch = collate_raster_inputs(inputs)
    rasterize_batch(batch, cfg)  # warm-up
    numpy_s, stack_s, torch_s, collate_s = [], [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        grids = [rasterize_sample(*a, cfg) for a in batch_args]
        numpy_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        {key: torch.from_numpy(np.stack([g[key] for g in grids])) for key in grids[0]}
        stack_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        collate_raster_inputs(inputs)
        collate_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        rasterize_batch(batch, cfg)
        torch_s.append(time.perf_counter() - t0)
    cuda_ms = None
    if torch.cuda.is_available():
        on_gpu = batch.to("cuda")
        rasterize_batch(on_gpu, cfg)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(20):
            rasterize_batch(on_gpu, cfg)
        torch.cuda.synchronize()
        cuda_ms = (time.perf_counter() - t0) / 20 * 1e3

    # Worker side: every every-agent-ego sample of each scenario in one call (its map cache warm).
    groups = []
    first_call = 0.0
    for scenario in with_samples[:40]:
        picked = sample_indices(scenario, cfg, every_agent_ego=True)
        current, poses, rows = many_args(scenario, picked, cfg)
        t0 = time.process_time()
        raster_inputs_many(scenario, current[:1], poses[:1], rows[:1], cfg)
        first_call += time.process_time() - t0
        groups.append((scenario, current, poses, rows))
    num_group_samples = sum(len(g[1]) for g in groups)
    worker = []
    for _ in range(max(1, repeats // 2)):
        t0 = time.process_time()
        for group in groups:
            raster_inputs_many(*group, cfg)
        worker.append(time.process_time() - t0)
    single = []
    for _ in range(max(1, repeats // 2)):
        t0 = time.process_time()
        for a in batch_args:
            raster_inputs(*a, cfg)
        single.append(time.process_time() - t0)
    sizes = [i.nbytes for g in groups for i in raster_inputs_many(*g, cfg)]
    return {
        "preset": name,
        "batch_size": batch_size,
        "numpy_ms_per_batch": 1e3 * min(numpy_s),
        "numpy_stack_ms_per_batch": 1e3 * min(stack_s),
        "raster_ms_per_batch": 1e3 * min(torch_s),
        "raster_ms_per_batch_cuda": cuda_ms,
        "collate_ms_per_batch": 1e3 * min(collate_s),
        "speedup_cpu": min(numpy_s) / min(torch_s),
        "speedup_cpu_with_stack": (min(numpy_s) + min(stack_s)) / min(torch_s),
        "worker_ms_per_sample": 1e3 * min(worker) / num_group_samples,
        "worker_samples": num_group_samples,
        "worker_scenarios": len(groups),
        "worker_first_call_ms_per_scenario": 1e3 * first_call / len(groups),
        "worker_single_ms_per_sample": 1e3 * min(single) / len(batch_args),
        "bytes_per_sample_mean": float(np.mean(sizes)),
        "bytes_per_sample_max": int(np.max(sizes)),
        "pickled_bytes_per_sample_batch": float(np.mean([len(pickle.dumps(i)) for i in inputs])),
        "numpy_grid_bytes_per_sample": float(np.mean([sum(v.nbytes for v in g.values()) for g in grids])),
        "batch_bytes": collate_raster_inputs(inputs).nbytes,
    }


def agreement(all_scenarios, name: str, extra: int) -> dict:
    import numpy as np

    from hpp.config import get_data_config
    from hpp.data.raster import rasterize_sample
    from hpp.data.raster_torch import collate_raster_inputs, raster_inputs_many, rasterize_batch
    from hpp.data.sampling import sample_indices

    cfg = get_data_config(name)
    same: dict[str, int] = {}
    cells: dict[str, int] = {}
    flow_error, samples = 0.0, 0
    for scenario in all_scenarios:
        t, sdc = int(scenario.current_index), int(scenario.sdc_index)
        picked = [(t, sdc)] if scenario.valid[sdc, t] else []
        others = [s for s in sample_indices(scenario, cfg, every_agent_ego=True) if s not in picked]
        if others and extra:
            picked += [others[i] for i in sorted(set(np.linspace(0, len(others) - 1, extra).round().astype(int)))]
        if not picked:
            continue
        current, poses, rows = many_args(scenario, picked, cfg)
        inputs = raster_inputs_many(scenario, current, poses, rows, cfg)
        for start in range(0, len(inputs), 8):
            out = rasterize_batch(collate_raster_inputs(inputs[start : start + 8]), cfg)
            for b in range(len(inputs[start : start + 8])):
                e = start + b
                expected = rasterize_sample(scenario, current[e], poses[e], rows[e], cfg)
                for key, value in expected.items():
                    got = out[key][b].numpy()
                    if key == "flow":
                        flow_error = max(flow_error, float(np.abs(got - value).max()))
                    else:
                        same[key] = same.get(key, 0) + int(np.count_nonzero(got == value))
                        cells[key] = cells.get(key, 0) + value.size
                samples += 1
    return {
        "samples": samples,
        "identical_cell_fraction": {key: same[key] / cells[key] for key in cells},
        "differing_cells": {key: cells[key] - same[key] for key in cells},
        "flow_max_abs_error": flow_error,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.environ.get("HPP_DATA", str(REPO.parent / "shared" / "data")))
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--agreement", action="store_true", help="also the agreement sweep over every scenario")
    parser.add_argument("--agreement-samples", type=int, default=4, help="every-agent-ego samples per scenario")
    parser.add_argument("--json", default=None, metavar="PATH")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from hpp.data.readers import iter_scenario_files, read_scenarios

    data = Path(args.data)
    womd = [s for p in iter_scenario_files([data / "womd" / "scenarionet"]) for s in read_scenarios(p)]
    results: dict = {"cpu": cpu_model(), "torch_threads": torch.get_num_threads(), "timing": {}}
    print(f"CPU: {results['cpu']}, 1 thread; times: min of {args.repeats}")
    header = (
        f"{'preset':<20}{'B':>3}{'numpy ms':>10}{'+stack ms':>11}{'torch ms':>10}{'speedup':>9}{'collate ms':>12}"
        f"{'worker ms/sample':>18}{'KB/sample':>11}{'numpy KB/sample':>17}"
    )
    print(header)
    for name, batch_size in CONFIGS:
        r = timing(womd, name, batch_size, args.repeats)
        results["timing"][name] = r
        print(
            f"{name:<20}{batch_size:>3}{r['numpy_ms_per_batch']:>10.1f}{r['numpy_stack_ms_per_batch']:>11.1f}"
            f"{r['raster_ms_per_batch']:>10.1f}"
            f"{r['speedup_cpu']:>9.2f}{r['collate_ms_per_batch']:>12.2f}{r['worker_ms_per_sample']:>18.3f}"
            f"{r['bytes_per_sample_mean'] / 1e3:>11.1f}{r['numpy_grid_bytes_per_sample'] / 1e3:>17.0f}"
        )
        if r["raster_ms_per_batch_cuda"] is not None:
            print(f"{'':<23}cuda: {r['raster_ms_per_batch_cuda']:.2f} ms per batch")

    if args.agreement:
        everything = list(womd)
        for sub in (("womd", "scenario"), ("nuscenes", "scenarionet"), ("av2", "scenarionet")):
            everything += [s for p in iter_scenario_files([data.joinpath(*sub)]) for s in read_scenarios(p)]
        results["agreement"] = {}
        print(f"\nagreement over {len(everything)} scenarios (identical cells; flow max abs error in cells)")
        for name in AGREEMENT_PRESETS:
            r = agreement(everything, name, args.agreement_samples)
            results["agreement"][name] = r
            fractions = ", ".join(f"{k} {v:.6f}" for k, v in r["identical_cell_fraction"].items())
            print(f"{name:<20}{r['samples']:>5} samples: {fractions}; flow {r['flow_max_abs_error']:.2g}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

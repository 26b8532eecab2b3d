"""The data path at full-WOMD scale: store size, sample-building throughput, rasters on the device.

    .venv/bin/python benchmarks/bench_data_path.py [--json OUT] [--pools 3] [--old-samples 240]

Everything runs in one process on one thread (torch, BLAS), on the shared WOMD data, side by side:

* **Size.** ``raw_bytes_per_scenario``: the two native Scenario TFRecords' bytes per scenario;
  ``store_bytes_per_scenario``: the scenario store (:mod:`hpp.data.store`) of the same scenarios
  (part files + manifest); ``store_bytes_ratio_raw`` their ratio (also for the 133 ScenarioNet
  pickles); ``shard_bytes_per_sample``: the old per-sample shards (``hpp prepare --format
  shards``) of ``womd_planning`` and ``womd_occflow`` samples.
* **Throughput** (``womd_planning``, every-agent-ego training samples of the train split, in the
  order training reads them: :class:`~hpp.data.store_dataset.GroupShuffleBatchSampler`'s pool
  shuffle). ``new_samples_per_s_core`` times everything a loader worker does over ``--pools``
  whole pools: decode each scenario from the store, build the vectors of every sample of each
  (scenario, step) group, the rasters' inputs, and collate batches of 8.
  ``old_samples_per_s_core`` times today's path, :func:`hpp.data.features.build_sample_with_info`
  with rasters and without (``--no-rasters``), over ``--old-samples`` of the same samples in the
  same order, the scenarios already decoded in memory (reading not counted: generous to the old
  path) with their per-scenario caches warm. ``build_speedup`` = new / old with rasters,
  ``vector_build_speedup`` = new / old without.
* **Equality** over the same samples: ``tensor_max_abs_diff`` (every vector field, new builder vs
  old, same decoded scenario), ``tensor_max_abs_diff_raw`` (new from the store vs old from the raw
  pickle: the store's quantisation), ``raster_cell_agreement`` (the lowest fraction of identical
  cells over the grid fields, torch on the batch vs numpy per sample) and ``flow_max_abs_err``.
* ``raster_ms_per_batch``: drawing a batch of 8 grids in torch (CPU here; CUDA when present).
* ``loader_samples_per_s``: a :func:`~hpp.data.store_dataset.store_loader` with 0 / 1 / 2 workers:
  the batches the workers ship (``vectors_only``), those batches with their grids drawn in the
  main process on this CPU (``with_cpu_rasters``; on a GPU that step is the device's), and
  feeding ``womd_planning`` training steps (forward, loss, backward, AdamW; batch 4), each count
  from cold caches over ``--loader-pools`` whole pools per worker (a pool's groups are built as
  its first batches touch them: a shorter stretch would time mostly builds). On a 2-core
  machine the workers share the cores with the main process, so more workers cannot help here.
* ``full_womd``: the store's disk for WOMD's 486,995 training scenarios, the core-hours of one
  epoch of every-agent-ego samples at the measured rate, and the loader cores one GPU needs at a
  stated GPU training throughput (measured when CUDA is present; otherwise GameFormer's
  ~160 samples/s on one data-centre GPU, from ``specs/womd-scale.md``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _common import cpu_model  # noqa: E402 (the script's folder is on sys.path)

WOMD_TRAIN_SCENARIOS = 486_995
#: specs/womd-scale.md: "GameFormer training ≈ 160 samples/s on one recent data-centre GPU".
STATED_GPU_SAMPLES_PER_S = 160.0
RASTER_FIELDS_BOOL = ("occ_agents", "occ_observed", "occ_occluded", "flow_origin_occupancy")


def dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and ".index" not in f.parts)


def measure_sizes(data: Path, work: Path) -> dict:
    from hpp.config import get_data_config
    from hpp.data.features import build_sample_with_info
    from hpp.data.readers import read_scenarios
    from hpp.data.sampling import sample_indices
    from hpp.data.shards import ShardWriter
    from hpp.data.store import ScenarioStore, write_store

    tfrecords = sorted((data / "womd" / "scenario").glob("*.tfrecord"))
    raw = sum(p.stat().st_size for p in tfrecords)
    write_store([str(p) for p in tfrecords], work / "store_tfrecord", progress=False)
    store_tf = ScenarioStore(work / "store_tfrecord")
    store_bytes = dir_bytes(work / "store_tfrecord")
    pickles = sorted((data / "womd" / "scenarionet").glob("*.pkl"))
    write_store([str(p) for p in pickles], work / "store_pickles", progress=False)
    store_pk = ScenarioStore(work / "store_pickles")
    pickle_bytes = sum(p.stat().st_size for p in pickles)
    store_pk_bytes = dir_bytes(work / "store_pickles")

    shard = {}
    scenario = next(iter(read_scenarios(tfrecords[0])))
    for preset in ("womd_planning", "womd_occflow"):
        cfg = get_data_config(preset)
        pairs = sample_indices(scenario, cfg, every_agent_ego=True)[:6]
        writer = ShardWriter(work / f"shards_{preset}", "bench")
        for c, e in pairs:
            writer.add(build_sample_with_info(scenario, c, e, cfg)[0], split="train", route_source="", record=0)
        path = writer.commit({})
        shard[preset] = dir_bytes(path) / max(1, len(pairs))
    return {
        "raw_bytes_per_scenario": raw / len(store_tf),
        "store_bytes_per_scenario": store_bytes / len(store_tf),
        "store_bytes_ratio_raw": store_bytes / raw,
        "store_scenarios_tfrecord": len(store_tf),
        "pickle_bytes_per_scenario": pickle_bytes / max(1, len(store_pk)),
        "store_bytes_per_scenario_pickles": store_pk_bytes / max(1, len(store_pk)),
        "store_bytes_ratio_pickles": store_pk_bytes / max(1, pickle_bytes),
        "store_files_per_1000_scenarios_pickles": 1000
        * len(list((work / "store_pickles").glob("*.parquet")))
        / max(1, len(store_pk)),
        "shard_bytes_per_sample": shard,
    }, work / "store_pickles"


def _max_abs(a, b) -> float:
    import numpy as np

    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return float("inf")
    if a.size == 0:
        return 0.0
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))


def measure_throughput(store_dir: Path, data: Path, pools: int, old_samples: int, batch_size: int = 8) -> dict:
    import numpy as np
    import torch

    from hpp.config import get_data_config
    from hpp.data.batch import RASTER_FIELDS, collate_deferred
    from hpp.data.features import build_sample_with_info
    from hpp.data.raster import rasterize_sample
    from hpp.data.readers import read_scenarios
    from hpp.data.store_dataset import GroupShuffleBatchSampler, StoreDataset

    cfg = get_data_config("womd_planning")
    dataset = StoreDataset(store_dir, cfg, split="train", every_agent_ego=True)
    sampler = GroupShuffleBatchSampler(
        dataset.group_bounds(), dataset.group_scenarios(), batch_size, shuffle=True, seed=0
    )
    batches = list(sampler)
    # The batches of the first `pools` pools (whole pools: their visits' scenarios are decoded and
    # their groups built, then every sample of the pool is drawn).
    sizes = dataset.index.group_sizes()
    pool_list = sampler._pools(0, np.random.default_rng([0, 0, 0]))
    pool_samples = int(sum(sizes[pool].sum() for pool in pool_list[:pools]))
    timed_batches = batches[: max(1, pool_samples // batch_size)]
    fresh = StoreDataset(store_dir, cfg, split="train", every_agent_ego=True)
    t0 = time.perf_counter()
    for items in timed_batches:
        collate_deferred([fresh[i] for i in items])
    new_s = time.perf_counter() - t0
    n_new = sum(len(b) for b in timed_batches)
    new_rate = n_new / new_s

    # Where a worker's time goes, over the same groups: decode, vectors, raster inputs, collation.
    from hpp.data.builder import build_vector_samples
    from hpp.data.raster_torch import raster_inputs_many

    groups = sorted({fresh.index.group_of(i) for b in timed_batches for i in b})
    parts = {"decode_ms": 0.0, "vectors_ms": 0.0, "raster_inputs_ms": 0.0}
    decoded = {}
    for g in groups:
        s_idx = int(fresh.index.group_scenario[g])
        t0 = time.perf_counter()
        scenario = decoded.get(s_idx) or fresh.store.scenario(s_idx)
        decoded[s_idx] = scenario
        t1 = time.perf_counter()
        lo, hi = int(fresh.index.group_start[g]), int(fresh.index.group_start[g + 1])
        pairs = list(zip(fresh.index.current_index[lo:hi].tolist(), fresh.index.ego_row[lo:hi].tolist()))
        vectors = build_vector_samples(scenario, pairs, cfg)
        t2 = time.perf_counter()
        raster_inputs_many(scenario, vectors.current_index, vectors.ego_pose, vectors.agent_track_index, cfg)
        t3 = time.perf_counter()
        parts["decode_ms"] += 1000 * (t1 - t0)
        parts["vectors_ms"] += 1000 * (t2 - t1)
        parts["raster_inputs_ms"] += 1000 * (t3 - t2)
    per_sample_ms = {k.replace("_ms", "_ms_per_sample"): v / n_new for k, v in parts.items()}
    per_sample_ms["total_ms_per_sample"] = 1000 * new_s / n_new
    per_sample_ms["scenarios_decoded"] = len(decoded)
    per_sample_ms["groups_built"] = len(groups)

    # The old path on a subsample of the same samples, same order, scenarios decoded in memory.
    flat = [i for b in timed_batches for i in b]
    picks = flat[:: max(1, len(flat) // old_samples)][:old_samples]
    jobs = []
    scenarios = {}
    for i in picks:
        g = dataset.index.group_of(i)
        s = int(dataset.index.group_scenario[g])
        if s not in scenarios:
            scenarios[s] = dataset.scenario(s)
        jobs.append((i, scenarios[s], int(dataset.index.current_index[i]), int(dataset.index.ego_row[i])))
    for _, scenario, c, e in jobs[:5]:  # warm the per-scenario caches the timed loop would keep
        build_sample_with_info(scenario, c, e, cfg, rasters=True)
    for _, scenario, c, e in jobs:
        build_sample_with_info(scenario, c, e, cfg, rasters=False)
    t0 = time.perf_counter()
    old_vec = [build_sample_with_info(s, c, e, cfg, rasters=False)[0] for _, s, c, e in jobs]
    old_vec_rate = len(jobs) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    old_full = [build_sample_with_info(s, c, e, cfg, rasters=True)[0] for _, s, c, e in jobs]
    old_full_rate = len(jobs) / (time.perf_counter() - t0)

    # Equality: new vs old on the same decoded scenario; new vs old from the raw file.
    new_samples = [fresh[i] for i, *_ in jobs]
    diff = 0.0
    for new, old in zip(new_samples, old_vec):
        for name, value in old.array_fields().items():
            if name in RASTER_FIELDS:
                continue
            diff = max(diff, _max_abs(getattr(new, name), value))
    raw_by_id = {}
    for scenario in scenarios.values():
        source = scenario.metadata.get("store_source")
        if source and Path(source.split("#")[0]).exists():
            raw_by_id[scenario.scenario_id] = next(iter(read_scenarios(source.split("#")[0])))
    diff_raw = 0.0
    for (i, scenario, c, e), new in zip(jobs, new_samples):
        raw = raw_by_id.get(scenario.scenario_id)
        if raw is None:
            continue
        old = build_sample_with_info(raw, c, e, cfg, rasters=False)[0]
        for name, value in old.array_fields().items():
            if name not in RASTER_FIELDS and name not in ("ego_pose",):
                diff_raw = max(diff_raw, _max_abs(getattr(new, name), value))

    # Rasters: torch on batches vs numpy per sample.
    agreement = {name: [0, 0] for name in ("bev_raster", *RASTER_FIELDS_BOOL)}
    flow_err = 0.0
    raster_times = []
    for start in range(0, len(new_samples), batch_size):
        chunk = new_samples[start : start + batch_size]
        if len(chunk) < batch_size:
            break
        deferred = collate_deferred(chunk)
        t0 = time.perf_counter()
        drawn = deferred.with_rasters(cfg)
        raster_times.append(time.perf_counter() - t0)
        for k, (_, scenario, c, e) in enumerate(jobs[start : start + batch_size]):
            ref = rasterize_sample(scenario, c, chunk[k].ego_pose, chunk[k].agent_track_index, cfg)
            for name in agreement:
                got = getattr(drawn, name)[k].numpy()
                agreement[name][0] += int((got == ref[name]).sum())
                agreement[name][1] += got.size
            flow_err = max(flow_err, _max_abs(drawn.flow[k].numpy(), ref["flow"]))
    cell_agreement = {name: same / max(1, total) for name, (same, total) in agreement.items()}
    raster_ms = 1000 * float(np.median(raster_times)) if raster_times else float("nan")
    gpu_ms = None
    if torch.cuda.is_available():
        deferred = collate_deferred(new_samples[:batch_size]).to("cuda")
        deferred.with_rasters(cfg)
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(10):
            deferred.with_rasters(cfg)
        torch.cuda.synchronize()
        gpu_ms = 100 * (time.perf_counter() - t0)
    del old_full
    return {
        "preset": "womd_planning",
        "batch_size": batch_size,
        "new_samples": n_new,
        "new_pools": int(pools),
        "old_samples": len(jobs),
        "old_samples_per_s_core": {"rasters": old_full_rate, "no_rasters": old_vec_rate},
        "new_samples_per_s_core": new_rate,
        "new_worker_breakdown": per_sample_ms,
        "build_speedup": new_rate / old_full_rate,
        "vector_build_speedup": new_rate / old_vec_rate,
        "tensor_max_abs_diff": diff,
        "tensor_max_abs_diff_raw": diff_raw,
        "raster_cell_agreement": min(cell_agreement.values()),
        "raster_cell_agreement_per_field": cell_agreement,
        "flow_max_abs_err": flow_err,
        "raster_ms_per_batch": {"cpu": raster_ms, "cuda": gpu_ms},
    }


def measure_loader(store_dir: Path, steps: int, pools: int = 2, batch_size: int = 4) -> dict:
    import numpy as np
    import torch

    from hpp.data.store_dataset import StoreDataset, store_loader
    from hpp.losses.hpp_loss import HPPLoss
    from hpp.presets import build_model, get_preset

    preset = get_preset("womd_planning")
    out: dict = {"batch_size": batch_size, "vectors_only": {}, "with_cpu_rasters": {}, "with_train_step": {}}
    dataset = StoreDataset(store_dir, preset.data, split="train", every_agent_ego=True)
    for workers in (0, 1, 2):
        for key, draw in (("vectors_only", False), ("with_cpu_rasters", True)):
            loader = store_loader(dataset, 8, shuffle=True, num_workers=workers, deferred_rasters=True)
            # Whole pools: a pool's groups are built as its first batches touch them, so a
            # stretch shorter than the pools W workers serve at once would time mostly builds.
            sizes = dataset.index.group_sizes()
            first = loader.batch_sampler._pools(0, np.random.default_rng([0, 0, 0]))[: pools * max(1, workers)]
            num_batches = int(sum(sizes[pool].sum() for pool in first)) // 8
            dataset._reset_cache()  # every count starts cold, as a fresh worker does
            iterator = iter(loader)
            t0, count = time.perf_counter(), 0
            for _ in range(num_batches):
                batch = next(iterator)
                if draw:
                    batch = batch.with_rasters(preset.data)
                count += batch.batch_size
            out[key][workers] = count / (time.perf_counter() - t0)
            del iterator, loader
    torch.manual_seed(0)
    model = build_model(preset).train()
    criterion = HPPLoss(occupancy_frames=preset.data.occupancy_frames)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    for workers in (0, 1, 2):
        loader = store_loader(dataset, batch_size, shuffle=True, num_workers=workers, deferred_rasters=True)
        iterator = iter(loader)
        next(iterator)
        t0, count = time.perf_counter(), 0
        for _ in range(steps):
            batch = next(iterator).with_rasters(preset.data)
            optimizer.zero_grad(set_to_none=True)
            criterion(model(batch), batch)["loss"].backward()
            optimizer.step()
            count += batch.batch_size
        out["with_train_step"][workers] = count / (time.perf_counter() - t0)
        del iterator, loader
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.environ.get("HPP_DATA", str(REPO.parent / "shared" / "data")))
    parser.add_argument(
        "--pools", type=int, default=2, help="whole pools (64 visits of ~64 samples) timed on the new path"
    )
    parser.add_argument("--loader-pools", type=int, default=1, help="whole pools per worker timed through the loader")
    parser.add_argument("--old-samples", type=int, default=240, help="samples timed on the old path")
    parser.add_argument("--train-steps", type=int, default=3, help="womd_planning steps per worker count")
    parser.add_argument("--json", default=None, metavar="OUT")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    data = Path(args.data)
    with tempfile.TemporaryDirectory(prefix="hpp-bench-data-") as tmp:
        work = Path(tmp)
        sizes, store_dir = measure_sizes(data, work)
        speed = measure_throughput(store_dir, data, args.pools, args.old_samples)
        loader = measure_loader(store_dir, args.train_steps, args.loader_pools)
    # Every-agent-ego womd_planning samples per training scenario (ours: 123,462 from 113).
    samples_per_scenario = 123_462 / 113
    epoch_samples = samples_per_scenario * WOMD_TRAIN_SCENARIOS
    gpu_rate = STATED_GPU_SAMPLES_PER_S
    result = {
        "cpu": cpu_model(),
        "threads": 1,
        **sizes,
        **speed,
        "loader_samples_per_s": loader,
        "full_womd": {
            "train_scenarios": WOMD_TRAIN_SCENARIOS,
            "store_disk_gb": sizes["store_bytes_per_scenario"] * WOMD_TRAIN_SCENARIOS / 1e9,
            "raw_disk_gb": sizes["raw_bytes_per_scenario"] * WOMD_TRAIN_SCENARIOS / 1e9,
            "old_shard_disk_tb": sizes["shard_bytes_per_sample"]["womd_planning"] * epoch_samples / 1e12,
            "samples_per_scenario_every_agent_ego": samples_per_scenario,
            "epoch_samples": epoch_samples,
            "epoch_core_hours_new": epoch_samples / speed["new_samples_per_s_core"] / 3600,
            "epoch_core_hours_old": epoch_samples / speed["old_samples_per_s_core"]["rasters"] / 3600,
            "gpu_samples_per_s": gpu_rate,
            "gpu_samples_per_s_source": "stated: GameFormer ~160 samples/s, one data-centre GPU (specs/womd-scale.md)",
            "cores_per_gpu_new": gpu_rate / speed["new_samples_per_s_core"],
            "cores_per_gpu_old": gpu_rate / speed["old_samples_per_s_core"]["rasters"],
        },
    }
    rows = [
        ("CPU", result["cpu"]),
        ("raw TFRecord bytes / scenario", f"{result['raw_bytes_per_scenario']:,.0f}"),
        ("store bytes / scenario", f"{result['store_bytes_per_scenario']:,.0f}"),
        ("store / raw (TFRecords)", f"{result['store_bytes_ratio_raw']:.3f}"),
        ("store / pickles", f"{result['store_bytes_ratio_pickles']:.3f}"),
        ("old shard bytes / sample (planning)", f"{sizes['shard_bytes_per_sample']['womd_planning']:,.0f}"),
        ("old shard bytes / sample (occ. flow)", f"{sizes['shard_bytes_per_sample']['womd_occflow']:,.0f}"),
        ("old samples/s/core, rasters", f"{speed['old_samples_per_s_core']['rasters']:.1f}"),
        ("old samples/s/core, no rasters", f"{speed['old_samples_per_s_core']['no_rasters']:.1f}"),
        ("new samples/s/core (store, all in)", f"{speed['new_samples_per_s_core']:.1f}"),
        ("build_speedup", f"{speed['build_speedup']:.1f}x"),
        ("vector_build_speedup", f"{speed['vector_build_speedup']:.1f}x"),
        ("tensor_max_abs_diff (same scenario)", f"{speed['tensor_max_abs_diff']:.2e}"),
        ("tensor_max_abs_diff vs raw (quantisation)", f"{speed['tensor_max_abs_diff_raw']:.2e}"),
        ("raster_cell_agreement (min)", f"{speed['raster_cell_agreement']:.6f}"),
        ("flow_max_abs_err (cells)", f"{speed['flow_max_abs_err']:.2e}"),
        ("raster ms / batch of 8 (CPU, 1 thread)", f"{speed['raster_ms_per_batch']['cpu']:.1f}"),
        ("loader samples/s, 0/1/2 workers", " / ".join(f"{v:.0f}" for v in loader["vectors_only"].values())),
        (
            "  + rasters drawn on this CPU",
            " / ".join(f"{v:.0f}" for v in loader["with_cpu_rasters"].values()),
        ),
        (
            "  with womd_planning steps (batch 4)",
            " / ".join(f"{v:.2f}" for v in loader["with_train_step"].values()),
        ),
        ("full WOMD: store disk", f"{result['full_womd']['store_disk_gb']:.0f} GB"),
        ("full WOMD: old shards", f"{result['full_womd']['old_shard_disk_tb']:.0f} TB"),
        (
            "full WOMD: epoch core-hours new / old",
            f"{result['full_womd']['epoch_core_hours_new']:.0f} / {result['full_womd']['epoch_core_hours_old']:.0f}",
        ),
        (
            "loader cores per GPU new / old",
            f"{result['full_womd']['cores_per_gpu_new']:.2f} / {result['full_womd']['cores_per_gpu_old']:.1f}",
        ),
    ]
    width = max(len(k) for k, _ in rows)
    for key, value in rows:
        print(f"{key:<{width}}  {value}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Sampling, splits, datasets with workers and DistributedSampler, the DataModule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, DistributedSampler

from hpp.config import DATA_PRESETS
from hpp.data.batch import HPPBatch, collate
from hpp.data.dataset import ScenarioDataset, split_of
from hpp.data.features import build_sample
from hpp.data.readers import read_scenarionet
from hpp.data.sampling import candidate_steps, sample_indices
from hpp.data.scenario import ObjectType

FILES = (
    "sd_waymo_1a146468873b7871.pkl",
    "sd_waymo_1b076986122dc653.pkl",
    "sd_waymo_1c8f1f7b63fc6118.pkl",
    "sd_waymo_1d71990efc3c6c0e.pkl",
)


@pytest.fixture(scope="module")
def files(shared_data: Path) -> list[Path]:
    return [shared_data / "womd" / "scenarionet" / name for name in FILES]


def test_split_of_reproduces_the_manifest(manifest):
    for row in manifest:
        assert split_of(row["scenario_id"]) == row["split"], row["scenario_id"]
        assert split_of(row["scenario_id"], {"split": "val"}) == "val"
    share = np.mean([split_of(f"id-{i}") == "val" for i in range(2000)])
    assert 0.12 < share < 0.18


def test_sampling_counts(shared_data: Path, womd_pickles):
    cfg = DATA_PRESETS["womd_planning"]
    womd91 = read_scenarionet(womd_pickles[8])  # 91 steps, current index 10
    assert womd91.num_steps == 91 and womd91.current_index == 10
    pairs = sample_indices(womd91, cfg)
    assert (10, womd91.sdc_index) in pairs
    assert [c for c, _ in pairs] == [10, 15, 20, 25, 30, 35, 40]
    occ = sample_indices(womd91, DATA_PRESETS["womd_occflow"])
    assert occ == [(10, womd91.sdc_index)]
    # history-only (11 steps): nothing
    short = read_scenarionet(shared_data / "womd" / "scenarionet" / "sd_waymo_1c8f1f7b63fc6118.pkl")
    assert short.num_steps == 11 and sample_indices(short, cfg) == []
    # 20 s scenario with current index 0: we choose the steps
    long = read_scenarionet(shared_data / "womd" / "scenarionet" / "sd_waymo_3ece8d267ce5847c.pkl")
    steps = [c for c, _ in sample_indices(long, cfg)]
    assert steps[0] == 10 and steps == list(range(10, long.num_steps - 50, 5))
    # every agent an ego: extra vehicles, each valid now with >= half its future
    aug = sample_indices(long, cfg, every_agent_ego=True)
    assert len(aug) > len(steps)
    for c, e in aug:
        assert long.valid[e, c] and long.object_types[e] == ObjectType.VEHICLE
        assert long.valid[e, c + 1 : c + 51].sum() * 2 >= 50 or e == long.sdc_index
    # nuScenes: every 5th step (keyframes), 1 keyframe apart
    nus = read_scenarionet(shared_data / "nuscenes" / "scenarionet" / "sd_nuscenes_scene-0061.pkl")
    ncfg = DATA_PRESETS["nuscenes"]
    nsteps = [c for c, _ in sample_indices(nus, ncfg)]
    assert nsteps[0] == 15 and all(c % 5 == 0 for c in nsteps) and np.all(np.diff(nsteps) == 5)
    assert nsteps[-1] + 60 <= nus.num_steps - 1
    # 2 Hz nuScenes trainval scene: native stride 1
    nus2 = read_scenarionet(shared_data / "nuscenes" / "scenarionet" / "sd_nuscenes_scene-0093.pkl")
    assert candidate_steps(nus2, ncfg)[:2] == [3, 4]


def test_scenario_dataset_with_workers(files):
    cfg = DATA_PRESETS["tiny"]
    dataset = ScenarioDataset(files, cfg)
    assert len(dataset) > 10
    assert any("no sample" in s["reason"] for s in dataset.skipped)  # the 11-step file
    file_id, record, c, e = dataset.index[3]
    direct = build_sample(read_scenarionet(dataset.files[file_id]), c, e, cfg)
    got = dataset[3]
    for name, value in direct.array_fields().items():
        np.testing.assert_array_equal(getattr(got, name), value, err_msg=name)
    loader = DataLoader(dataset, batch_size=4, num_workers=2, collate_fn=collate)
    seen = 0
    for batch in loader:
        assert isinstance(batch, HPPBatch)
        assert batch.agent_history.dtype == torch.float32 and batch.agent_valid[:, 0].all()
        seen += batch.batch_size
        if seen >= 8:
            break
    assert seen >= 8


def test_splits_partition(files):
    cfg = DATA_PRESETS["tiny"]
    full = ScenarioDataset(files, cfg)
    train, val = ScenarioDataset(files, cfg, split="train"), ScenarioDataset(files, cfg, split="val")
    assert len(train) + len(val) == len(full) and len(val) > 0 and len(train) > 0


def test_distributed_sampler_partitions(files):
    dataset = ScenarioDataset(files, DATA_PRESETS["tiny"])
    parts = [
        list(DistributedSampler(dataset, num_replicas=2, rank=r, shuffle=True, seed=3, drop_last=True))
        for r in range(2)
    ]
    assert set(parts[0]).isdisjoint(parts[1])
    assert len(parts[0]) == len(parts[1]) == len(dataset) // 2
    # a rank's loader gives the samples of its indices
    loader = DataLoader(
        dataset,
        batch_size=2,
        sampler=DistributedSampler(dataset, num_replicas=2, rank=1, shuffle=False),
        collate_fn=collate,
    )
    first = next(iter(loader))
    index = list(DistributedSampler(dataset, num_replicas=2, rank=1, shuffle=False))[:2]
    expected = [dataset.index[i][2] for i in index]
    assert first.current_index.tolist() == expected


def test_datamodule(files):
    from hpp.data.dataset import HPPDataModule

    module = HPPDataModule("tiny", data=files, batch_size=3, num_workers=0)
    module.setup("fit")
    train = module.train_dataloader()
    batch = next(iter(train))
    assert isinstance(batch, HPPBatch) and batch.batch_size <= 3
    assert len(module.val_dataloader().dataset) > 0
    import lightning.pytorch as pl

    assert isinstance(module, pl.LightningDataModule)

"""The resumable sampler/loader used by training (mid-epoch resume, rank partitions)."""

from __future__ import annotations

import torch
from torch.utils.data import TensorDataset

from hpp.data.resumable import ResumableDataLoader, ResumableSampler


def test_ranks_partition_an_epoch():
    ranks = [list(ResumableSampler(10, shuffle=True, seed=3, rank=r, world_size=2)) for r in range(2)]
    assert sorted(ranks[0] + ranks[1]) == list(range(10))
    assert len(ranks[0]) == len(ranks[1]) == 5


def test_epoch_order_is_a_function_of_seed_and_epoch():
    a, b = ResumableSampler(20, seed=1), ResumableSampler(20, seed=1)
    a.set_epoch(2), b.set_epoch(2)
    assert list(a) == list(b)
    b.set_epoch(3)
    assert list(a) != list(b)


def test_loader_resumes_on_the_next_unseen_batch():
    dataset = TensorDataset(torch.arange(23))
    loader = ResumableDataLoader(dataset, ResumableSampler(23, seed=5), batch_size=4)
    loader.sampler.set_epoch(1)
    full = [b[0].tolist() for b in loader]
    it = iter(loader)
    seen = [next(it)[0].tolist() for _ in range(3)]
    state = loader.state_dict()
    assert state == {"epoch": 1, "batches_done": 3, "seed": 5}
    fresh = ResumableDataLoader(dataset, ResumableSampler(23, seed=0), batch_size=4)
    fresh.load_state_dict(state)
    rest = [b[0].tolist() for b in fresh]
    assert seen + rest == full
    # The following epoch starts from its beginning again.
    fresh.sampler.set_epoch(2)
    assert sum(len(b[0]) for b in fresh) == 23


def test_a_checkpoint_at_the_end_of_an_epoch_resumes_with_the_whole_next_epoch():
    # The intermittent kill/resume failure: the kill landed just after the checkpoint of the
    # epoch's last batch; Lightning resumes with the next epoch, which must not be skipped.
    dataset = TensorDataset(torch.arange(24))
    loader = ResumableDataLoader(dataset, ResumableSampler(24, seed=5), batch_size=4)
    loader.sampler.set_epoch(0)
    assert len(list(loader)) == 6
    state = loader.state_dict()
    assert state == {"epoch": 0, "batches_done": 6, "seed": 5}
    fresh = ResumableDataLoader(dataset, ResumableSampler(24, seed=0), batch_size=4)
    fresh.load_state_dict(state)
    fresh.sampler.set_epoch(1)
    reference = ResumableSampler(24, seed=5)
    reference.set_epoch(1)
    assert [i for b in fresh for i in b[0].tolist()] == list(reference)

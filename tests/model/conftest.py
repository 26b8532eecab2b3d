"""Fixtures for the network tests.

``make_batch(data_cfg, batch_size, seed) -> HPPBatch`` builds a batch of REAL WOMD samples
(shared ScenarioNet pickles through ``build_sample`` + ``collate``) for any
:class:`~hpp.config.DataConfig`; sample 0 always comes from a scenario with fewer tracks than
agent slots, so padding is present. ``random_batch`` (same contract, random values) remains for
the operation-count test, which must vary sizes freely. The builders are in
:mod:`tests.helpers.model`.
"""

from __future__ import annotations

import pytest

from hpp.config import DataConfig
from hpp.data.batch import HPPBatch
from tests.helpers.model import random_batch, real_batch


@pytest.fixture
def make_batch(shared_data):
    """``make_batch(data_cfg, batch_size, seed) -> HPPBatch`` of real WOMD samples."""

    def _make(data_cfg: DataConfig, batch_size: int = 2, seed: int = 0) -> HPPBatch:
        return real_batch(shared_data, data_cfg, batch_size, seed)

    return _make


@pytest.fixture
def make_random_batch():
    """Random batches of the contract's shapes, for tests that vary sizes (operation counts)."""
    return random_batch

"""Refinement tests run single-threaded; their scenes are in :mod:`tests.helpers.refine`."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    """These tests run tiny ops on a shared 2-core machine, where intra-op threads only spin
    against each other; use one thread here and restore the setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)

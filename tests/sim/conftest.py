"""Sim tests: single-threaded torch (the follower's tiny solves are 10x slower with thread
contention on shared cores); the scenario builders are in :mod:`tests.helpers.sim`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hpp.data.scenario import Scenario
from tests.helpers.sim import braking_profile, make_scenario, track


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def lead_braking_scenario() -> Scenario:
    """Ego at 10 m/s; a lead vehicle 20 m ahead brakes at 8 m/s^2 to a stop at t = 1 s; the
    logged ego brakes at 4 m/s^2 from t = 1 s and stops well behind it."""
    t = 0.1 * np.arange(91)
    ego = track(braking_profile(t, 0.0, 10.0, 1.0, 4.0), 0.0)
    lead = track(braking_profile(t, 20.0, 10.0, 1.0, 8.0), 0.0)
    return make_scenario([ego, lead], scenario_id="lead_braking")

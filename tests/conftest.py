"""Shared fixtures: the real scenarios in ../shared/data (or $HPP_DATA).

Outside CI a missing data directory skips the data tests; in CI (CI=true) it is a failure.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    return Path(os.environ.get("HPP_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = data_root()
    if not (root / "MANIFEST.csv").exists():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"shared data not found at {root} (set HPP_DATA); CI requires it")
        pytest.skip(f"shared data not found at {root}")
    return root


@pytest.fixture(scope="session")
def manifest(shared_data: Path) -> list[dict[str, str]]:
    with open(shared_data / "MANIFEST.csv", newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="session")
def womd_pickles(shared_data: Path) -> list[Path]:
    return sorted((shared_data / "womd" / "scenarionet").glob("*.pkl"))


@pytest.fixture(scope="session")
def womd_tfrecords(shared_data: Path) -> list[Path]:
    return sorted((shared_data / "womd" / "scenario").glob("*.tfrecord"))

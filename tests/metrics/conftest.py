"""The reference environment (Waymo's official code on TensorFlow, ``.venv-ref``) for the
cross-check tests: outside CI its absence skips them, in CI (CI=true) it fails them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from hpp.metrics.reference import reference_python


@pytest.fixture(scope="session")
def reference_env() -> Path:
    python = reference_python()
    if python is None:
        message = "reference environment .venv-ref missing (run `make reference-env`)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message + "; CI requires it")
        pytest.skip(message)
    return python

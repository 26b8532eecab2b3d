"""hpp.runtime.tune_allocator: set on glibc, once per process, off with HPP_DEFAULT_MALLOC=1.
(Its effect, page faults and time per forward, is measured in benchmarks/bench_model.py: a
fault count depends on the heap's history and is no stable test.)"""

import os
import platform
import subprocess
import sys

import pytest

from hpp.runtime import tune_allocator

_PROBE = "from hpp.runtime import tune_allocator; print(tune_allocator(), tune_allocator())"


def _run(env_extra: dict) -> str:
    done = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True, env={**os.environ, **env_extra}
    )
    return done.stdout.strip()


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_tune_allocator_sets_glibc_thresholds_once():
    assert _run({}) == "True True"
    assert _run({"HPP_DEFAULT_MALLOC": "1"}) == "False False"


def test_tune_allocator_is_idempotent():
    first = tune_allocator()
    assert tune_allocator() is first

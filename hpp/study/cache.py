"""The study's files on disk: atomic JSON writes and evaluation results cached under a key.

A cache file is ``{"key": {...}, "result": {...}}``; the key holds everything the result
depends on (the checkpoint's sha256, the samples, the settings), so a cache file is used only
while the study still asks for exactly that evaluation.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np


def json_default(x: Any) -> Any:
    """numpy scalars / arrays and tuples for :func:`json.dumps`."""
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_json(path: Path, value: Any) -> None:
    """Write ``value`` as JSON atomically (``path.<pid>.tmp`` renamed over ``path``): a study
    killed while writing never leaves half a file that a later invocation would trust, and two
    ``--only`` invocations side by side that both write one result (constant velocity) never
    rename each other's temporary file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(value, indent=1, default=json_default))
    os.replace(tmp, path)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _normalised(key: dict) -> Any:
    """The key as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(key, default=json_default))


def read_cached(path: Path, key: dict) -> dict | None:
    """The cached result at ``path`` if its key is ``key``, else ``None``."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return saved["result"] if saved.get("key") == _normalised(key) else None


def cached(path: Path, key: dict, compute: Callable[[], dict]) -> tuple[dict, bool]:
    """``(result, computed)``: the cached result if its key matches, else ``compute()``
    (written with its key)."""
    result = read_cached(path, key)
    if result is not None:
        return result, False
    if Path(path).exists():
        print(
            f"hpp study: {Path(path).name} is stale (the study or the checkpoint changed); recomputing", file=sys.stderr
        )
    result = compute()
    write_json(path, {"key": key, "result": result})
    return result, True

"""Helpers shared by the benchmark scripts (imported as ``_common``: a script's own folder is on
``sys.path``): the CPU's name for the reports, and ``--source DIR``, which imports ``hpp`` from
another checkout of the repository (e.g. ``git worktree add /tmp/before COMMIT``) for
before/after measurements in one session."""

from __future__ import annotations

import platform
import sys
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def use_checkout_from_argv(default: Path) -> Path:
    """The checkout ``hpp`` is imported from: ``--source DIR`` of ``sys.argv``, else ``default``.
    The editable install's import hook, which would otherwise always win, is removed."""
    if "--source" not in sys.argv:
        return default
    source = Path(sys.argv[sys.argv.index("--source") + 1]).resolve()
    sys.meta_path[:] = [f for f in sys.meta_path if "__editable__" not in getattr(f, "__module__", "")]
    sys.path.insert(0, str(source))
    return source

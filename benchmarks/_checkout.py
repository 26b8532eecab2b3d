"""``--source DIR`` for the benchmark scripts: import ``hpp`` from another checkout of the
repository (e.g. ``git worktree add /tmp/before COMMIT``), for before/after measurements in one
session. The editable install's import hook, which would otherwise always win, is removed."""

from __future__ import annotations

import sys
from pathlib import Path


def use_checkout_from_argv(default: Path) -> Path:
    """The checkout ``hpp`` is imported from: ``--source DIR`` of ``sys.argv``, else ``default``."""
    if "--source" not in sys.argv:
        return default
    source = Path(sys.argv[sys.argv.index("--source") + 1]).resolve()
    sys.meta_path[:] = [f for f in sys.meta_path if "__editable__" not in getattr(f, "__module__", "")]
    sys.path.insert(0, str(source))
    return source

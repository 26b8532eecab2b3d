"""Where hpp's shipped files live (no heavy imports, so CLI help stays fast)."""
from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).resolve().parent / "assets"
#: The trained model shipped with the package; every ``--checkpoint`` option defaults to it.
DEFAULT_CHECKPOINT = ASSETS / "hpp_tiny.pt"

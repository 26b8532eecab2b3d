"""Where hpp's shipped files live (no heavy imports, so CLI help stays fast)."""

from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).resolve().parent / "assets"
#: The small model the tests run (preset ``tiny``: 3 s plans, N_A 6; docs/model_card_tiny.md).
TINY_CHECKPOINT = ASSETS / "hpp_tiny.pt"
#: The WOMD planner at the paper's task geometry (preset ``womd_small``: 5 s plans at 10 Hz,
#: N_A 11, the 64 m grid; docs/model_card_womd_small.md).
WOMD_CHECKPOINT = ASSETS / "hpp_womd_small.pt"
#: The occupancy-flow model at the Waymo benchmark's own geometry (preset ``womd_occflow_small``:
#: 256x256 grid, 8 frames at 1 Hz, N_A 33, flow / occluded heads; docs/model_card_womd_occflow_small.md).
OCCFLOW_CHECKPOINT = ASSETS / "hpp_womd_occflow_small.pt"
#: What every ``--checkpoint`` option (eval, simulate, render, demo) defaults to.
DEFAULT_CHECKPOINT = WOMD_CHECKPOINT

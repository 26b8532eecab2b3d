"""Pictures for checking data and predictions by eye (matplotlib, Agg backend)."""

from __future__ import annotations

import os
from pathlib import Path


def save_figure(fig, out_png: str | os.PathLike, dpi: int) -> Path:
    """Lay out, write (creating the folder) and close a matplotlib figure; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=dpi)
    plt.close(fig)
    return out_png

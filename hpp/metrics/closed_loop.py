"""Closed-loop statistics for the log-replay simulator (spec §2.4, DIPP ``closed_loop_test.py`` /
``utils/simulator.py``).

Per scenario: ``collision`` and ``off_route`` flags, ``success = not collision and not off_route``
(the paper's success rate **[unverified from the paper text]**), ``progress`` = path length driven
(m), mean ``|acc|``, ``|jerk|``, ``|lat_acc|`` of the executed trajectory (DIPP's simulator takes the
heading ``traj[:-1, 2]``; its open-loop ``test_utils`` uses ``traj[1:, 2]``), and the position error
to the logged expert at 3/5/8 s (steps 29/49/79 at 10 Hz, the executed trajectory padded with its
last point when the episode ended early). DIPP's code uses 3/5/10 s; HPP reports 3/5/8 s.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torchmetrics import Metric

from hpp.metrics._common import ArrayLike, as_tensor, safe_div, step_index, to_float
from hpp.metrics.planning import dynamics

CLOSED_LOOP_SECONDS = (3.0, 5.0, 8.0)


def closed_loop_statistics(
    executed: ArrayLike,
    log: ArrayLike,
    collision: bool,
    off_route: bool,
    dt: float = 0.1,
    seconds: Sequence[float] = CLOSED_LOOP_SECONDS,
    heading_from: str = "previous",
) -> dict[str, float]:
    """Statistics of one episode.

    Args:
        executed: ``(T, 3)`` executed ego [x, y, heading] from the episode start (T >= 1).
        log: ``(T_log, 3)`` logged expert from the same start.
        collision, off_route: episode end flags.
    Returns:
        ``progress, acc, jerk, lat_acc, success, collision, off_route`` and ``l2_<s>s`` per
        horizon present in the log (NaN for dynamics when the episode is too short).
    """
    ex, lg = as_tensor(executed), as_tensor(log)
    seg = torch.diff(ex[:, :2], dim=0)
    out = {
        "progress": to_float(torch.linalg.vector_norm(seg, dim=-1).sum()),
        "collision": float(bool(collision)),
        "off_route": float(bool(off_route)),
        "success": float(not collision and not off_route),
    }
    if ex.shape[0] >= 4:
        out.update({k: to_float(v) for k, v in dynamics(ex, dt, heading_from).items()})
    else:
        out.update({"acc": float("nan"), "jerk": float("nan"), "lat_acc": float("nan")})
    for s in seconds:
        i = step_index(s, dt)
        if i < lg.shape[0]:
            pos = ex[min(i, ex.shape[0] - 1), :2]  # pad with the last executed point
            out[f"l2_{s:g}s"] = to_float(torch.linalg.vector_norm(pos - lg[i, :2]))
    return out


class ClosedLoopMetrics(Metric):
    """Means over episodes of :func:`closed_loop_statistics` (``update(stats: dict)`` per episode,
    or a list of them). Horizons missing in an episode are not counted for it."""

    full_state_update = False

    def __init__(self, seconds: Sequence[float] = CLOSED_LOOP_SECONDS, **kwargs):
        super().__init__(**kwargs)
        self.keys = ["progress", "acc", "jerk", "lat_acc", "success", "collision", "off_route"] + [
            f"l2_{s:g}s" for s in seconds
        ]
        self.add_state("total", torch.zeros(len(self.keys), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros(len(self.keys), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, stats) -> None:
        for st in [stats] if isinstance(stats, dict) else stats:
            vals = torch.tensor([st.get(k, float("nan")) for k in self.keys], dtype=torch.float64)
            ok = ~torch.isnan(vals)
            self.total += torch.where(ok, vals, torch.zeros_like(vals))
            self.count += ok.to(torch.float64)

    def compute(self) -> dict[str, torch.Tensor]:
        return {k: safe_div(self.total[i], self.count[i]) for i, k in enumerate(self.keys)}

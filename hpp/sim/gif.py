"""Closed-loop GIFs: one matplotlib frame every ``every`` steps (ego red, agents grey, reference
route dashed green, current plan blue), written with imageio. Optional and cheap: low dpi, the
map drawn once, artists updated in place."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from hpp.data.scenario import HEADING, LENGTH, WIDTH, MapKind, Scenario
from hpp.sim.collision import box_corners


@dataclass
class Frame:
    ego_box: np.ndarray  # (5,) [x, y, heading, length, width]
    agent_boxes: np.ndarray  # (M, 5)
    plan: np.ndarray | None = None  # (T, 2) world
    text: str = ""


_COLOURS = {
    MapKind.LANE: "#c8c8c8",
    MapKind.ROAD_LINE: "#9a9a9a",
    MapKind.ROAD_EDGE: "#303030",
    MapKind.CROSSWALK: "#d0b060",
}


def _map_items(scenario: Scenario) -> list[tuple[str, np.ndarray, str]]:
    return [
        (f.id, np.asarray(f.points[:, :2]), _COLOURS[f.kind])
        for f in scenario.map_features
        if f.kind in _COLOURS and len(f.points) >= 2
    ]


def map_polylines(scenario: Scenario) -> list[tuple[np.ndarray, str]]:
    """(points (P, 2), colour) of the scenario's lanes, lines and edges."""
    return [(p, c) for _, p, c in _map_items(scenario)]


def write_gif(
    path: str | Path,
    polylines: Sequence[tuple[np.ndarray, str]],
    frames: Sequence[Frame],
    route: np.ndarray | None = None,
    dpi: int = 60,
    view_m: float = 45.0,
    every: int = 2,
    title: str = "",
    step_s: float = 0.1,
) -> Path:
    """Render ``frames[::every]`` (plus the last one) to ``path``, in real time (each frame shown
    ``every * step_s`` seconds)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import imageio.v2 as imageio
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Polygon

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    chosen = list(frames[:: max(1, every)])
    if frames and chosen[-1] is not frames[-1]:
        chosen.append(frames[-1])
    fig, ax = plt.subplots(figsize=(5, 5), dpi=dpi)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if polylines:
        ax.add_collection(
            LineCollection([p for p, _ in polylines], colors=[c for _, c in polylines], linewidths=0.8, zorder=1)
        )
    if route is not None and len(route) >= 2:
        ax.plot(route[:, 0], route[:, 1], "--", color="#2ca02c", lw=1.2, zorder=2)
    agents = PolyCollection([], facecolors="#7f7f7f", edgecolors="k", linewidths=0.5, zorder=3)
    ax.add_collection(agents)
    ego = Polygon(np.zeros((4, 2)), closed=True, facecolor="#d62728", edgecolor="k", lw=0.8, zorder=5)
    ax.add_patch(ego)
    (plan_line,) = ax.plot([], [], "-", color="#1f77b4", lw=1.5, zorder=4)
    label = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=8)
    images = []
    for fr in chosen:
        ego.set_xy(box_corners(np.asarray(fr.ego_box, np.float64)))
        boxes = np.asarray(fr.agent_boxes, np.float64).reshape(-1, 5)
        agents.set_verts(list(box_corners(boxes)) if len(boxes) else [])
        if fr.plan is not None and len(fr.plan):
            plan_line.set_data(fr.plan[:, 0], fr.plan[:, 1])
        else:
            plan_line.set_data([], [])
        x, y = fr.ego_box[:2]
        ax.set_xlim(x - view_m, x + view_m)
        ax.set_ylim(y - view_m, y + view_m)
        label.set_text(f"{title}\n{fr.text}" if title else fr.text)
        fig.canvas.draw()
        images.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    imageio.mimsave(path, images, duration=1000.0 * max(1, every) * step_s, loop=0)
    return path


def _boxes_at(scenario: Scenario, step: int, exclude: int) -> np.ndarray:
    rows = np.flatnonzero(scenario.valid[:, step])
    rows = rows[rows != exclude]
    return scenario.states[rows, step][:, [0, 1, HEADING, LENGTH, WIDTH]]


def log_replay_gif(path: str | Path, scenario: Scenario, result, every: int = 2, dpi: int = 60) -> Path:
    """GIF of a :class:`hpp.sim.log_replay.EpisodeResult` recorded with ``record=True``."""
    ego = scenario.sdc_index
    dims = scenario.states[ego, result.start_index, [LENGTH, WIDTH]]
    plans = dict(result.plans)
    frames, current = [], None
    for i, st in enumerate(result.executed):
        step = result.start_index + i
        current = plans.get(step, current)
        frames.append(
            Frame(
                ego_box=np.array([st[0], st[1], st[2], dims[0], dims[1]]),
                agent_boxes=_boxes_at(scenario, step, ego),
                plan=None if current is None else current[:, :2],
                text=f"t={(step - result.start_index) * scenario.dt:4.1f}s v={st[3]:4.1f}m/s",
            )
        )
    s = result.stats
    title = f"{s['planner']} @{s['replan_hz']:g}Hz {s['scenario_id']}: {s['end_reason']}"
    return write_gif(path, map_polylines(scenario), frames, route=result.route, every=every, dpi=dpi, title=title)


def interactive_gif(path: str | Path, result, every: int = 2, dpi: int = 60) -> Path:
    """GIF of a :class:`hpp.sim.interactive.InteractiveResult` recorded with ``record=True``."""
    frames = []
    for scenario, plan in result.frames:
        t = scenario.current_index
        st = scenario.states[scenario.sdc_index, t]
        frames.append(
            Frame(
                ego_box=st[[0, 1, HEADING, LENGTH, WIDTH]],
                agent_boxes=_boxes_at(scenario, t, scenario.sdc_index),
                plan=None if plan is None else plan[:, :2],
                text=f"v={np.hypot(st[7], st[8]):4.1f}m/s",
            )
        )
    longest: dict[str, tuple[np.ndarray, str]] = {}
    for scenario, _ in result.frames[::10] + result.frames[-1:]:
        for fid, pts, colour in _map_items(scenario):
            if fid not in longest or len(pts) > len(longest[fid][0]):
                longest[fid] = (pts, colour)
    polylines = list(longest.values())
    s = result.stats
    return write_gif(
        path,
        polylines,
        frames,
        every=every,
        dpi=dpi,
        title=f"{s['planner']} @{s['replan_hz']:g}Hz {s['scenario_id']}: {s['end_reason']}",
    )

"""WOMD log-replay closed loop (paper Table 7; DIPP/GameFormer conventions, metrics spec §2.4).

Protocol (:func:`simulate_log_replay`):

* The ego (the scenario's SDC) is driven by the planner from the end of the first history window
  (:func:`episode_start`: step 10 of a 91-step WOMD scenario) to the end of the log (or
  ``max_steps``); every
  other agent replays its log (non-reactive).
* The simulation steps at the log's rate (10 Hz). The planner is called every
  ``round(1 / (replan_hz * dt))`` steps (2 Hz as in the paper → every 5 steps; 10 Hz → every
  step); in between, the ego follows the latest plan through the kinematic bicycle model
  (:class:`hpp.sim.follower.BicycleFollower`: plan → clamped controls → rollout from the ego's
  actual state).
* The planner sees the scenario with the simulated ego written into the ego track up to the
  current step; the ego's log *after* the current step is left in place, so the route, the goal
  and the (unused) ground-truth future come from the log as in DIPP/GameFormer.
* Episode end: **collision** (oriented-box overlap, :func:`hpp.sim.collision.boxes_overlap`, of
  the ego with *any* agent valid at that step), **off-route** (ego centre more than
  ``off_route_m`` = 5 m from the reference path) or **end of log**.
  The reference path is the expert's logged path from the start (valid steps), extended straight
  by ``route_extension_m`` beyond its last point (an ego ahead of the log is not off-route).
  (agent, step) pairs where the *logged* ego box already overlaps the agent's box are label
  artifacts and are ignored (1 of the 131 shared WOMD scenarios has them: pedestrians next to the
  SDC); their count is reported as ``ignored_log_overlaps``.
* Also reported: the *predicted-only* variant of DIPP (collisions only with the agents the
  planner's sample holds, i.e. :func:`hpp.data.features.select_agents`' ``N_A - 1`` agents at
  the latest replanning step; its episode runs on until such a collision, so the simulation
  continues past a collision with a background agent), and whether the (all-agents) collision is
  *at fault*: not at fault when the ego stands still (< 0.5 m/s) or the other agent hits it from
  behind (its centre behind the ego's centre in the ego frame and closing faster than the ego
  drives) — a non-reactive logged vehicle runs into an ego that braked earlier than the log.
* Metrics per episode: :func:`hpp.metrics.closed_loop.closed_loop_statistics` on the executed
  ego trajectory (start state included) — progress (m), mean |acc|, |jerk|, |lat acc| — and the
  position error to the expert at 3/5/8 s after the start (steps start+30/50/80; the executed
  trajectory padded with its last point when the episode ended early; NaN where the log is
  invalid or too short). The expert's own statistics over its logged trajectory from the start
  to the simulation horizon are reported alongside (``log_*``).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hpp.config import DataConfig, get_data_config
from hpp.data.features import native_stride, select_agents
from hpp.data.scenario import BOX_SIZE, HEADING, LENGTH, POSITION_XY, VX, VY, WIDTH, Z, Scenario
from hpp.sim.collision import boxes_overlap
from hpp.sim.follower import BicycleFollower, ExactFollower, plan_in_world
from hpp.sim.planners import Planner


@dataclass(frozen=True)
class LogReplayConfig:
    """Settings of :func:`simulate_log_replay` (see the module docstring)."""
    replan_hz: float = 2.0
    off_route_m: float = 5.0
    route_extension_m: float = 50.0
    max_steps: int | None = None
    start_index: int | None = None
    continue_for_predicted: bool = True
    record: bool = False
    at_fault_min_speed: float = 0.5

    def replan_every(self, dt: float) -> int:
        if self.replan_hz <= 0:
            raise ValueError("replan_hz must be positive")
        return max(1, int(round(1.0 / (self.replan_hz * dt))))


@dataclass
class EpisodeResult:
    """One closed-loop episode.

    ``executed``: ``(T, 4)`` world [x, y, heading, speed] from the start step (index 0) to the
    episode's end (all-agents variant). ``stats``: the per-scenario record (JSON-ready).
    ``frames`` (only with ``record``): per executed step ``(step, plan_world (T_p, 2) or None)``.
    """
    scenario_id: str
    start_index: int
    end_index: int
    executed: np.ndarray
    stats: dict[str, Any]
    route: np.ndarray
    plans: list[tuple[int, np.ndarray]] = field(default_factory=list)


def episode_start(scenario: Scenario, cfg: LogReplayConfig, data_cfg: DataConfig) -> int:
    """The step the planner takes over: ``cfg.start_index``, else the end of the first full
    history window, ``max(current_index, (T_h - 1) * stride)`` (WOMD: step 10; a short file whose
    reader inferred ``current_index = 0`` does not start without history)."""
    if cfg.start_index is not None:
        return int(cfg.start_index)
    return max(int(scenario.current_index), (data_cfg.history_steps - 1) * native_stride(scenario, data_cfg))


def replay_skip_reason(scenario: Scenario, cfg: LogReplayConfig, data_cfg: DataConfig) -> str | None:
    """Why the scenario cannot be driven by :func:`simulate_log_replay` (``None``: it can): no
    logged step after the start, the SDC invalid at the start, or no logged SDC future after
    it (a test-split file)."""
    start = episode_start(scenario, cfg, data_cfg)
    if start >= scenario.num_steps - 1:
        return "no logged step after the first history window"
    if not scenario.valid[scenario.sdc_index, start]:
        return "SDC invalid at the start"
    if not scenario.valid[scenario.sdc_index, start + 1:].any():
        return "no logged SDC future after the first history window (test split?)"
    return None


def reference_path(scenario: Scenario, ego_row: int, start: int, extension_m: float) -> np.ndarray:
    """The expert's logged path from ``start`` (valid steps, world ``(P, 2)``), extended straight
    by ``extension_m`` beyond its last point."""
    steps = np.arange(start, scenario.num_steps)
    steps = steps[scenario.valid[ego_row, steps]]
    pts = scenario.states[ego_row, steps, :2]
    keep = [0]
    for i in range(1, len(pts)):
        if np.hypot(*(pts[i] - pts[keep[-1]])) >= 0.1:
            keep.append(i)
    pts = pts[keep]
    if len(pts) >= 2 and np.hypot(*(pts[-1] - pts[-2])) > 1e-6:
        direction = pts[-1] - pts[-2]
    else:
        h = scenario.states[ego_row, steps[-1], HEADING]
        direction = np.array([math.cos(h), math.sin(h)])
    direction = direction / max(np.linalg.norm(direction), 1e-9)
    return np.concatenate([pts, pts[-1:] + extension_m * direction[None]], 0)


def distance_to_polyline(point: np.ndarray, polyline: np.ndarray) -> float:
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(((point - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return float(np.hypot(*(a + t[:, None] * ab - point).T).min())


def _at_fault(ego_box: np.ndarray, ego_speed: float, other: np.ndarray, min_speed: float) -> bool:
    """Heuristic fault of the ego in a collision with ``other`` (a states row), see module doc."""
    if ego_speed < min_speed:
        return False
    c, s = math.cos(ego_box[2]), math.sin(ego_box[2])
    rel = other[:2] - ego_box[:2]
    x_rel = c * rel[0] + s * rel[1]
    v_other_lon = c * other[VX] + s * other[VY]
    if x_rel < 0 and v_other_lon > ego_speed:
        return False
    return True


def simulate_log_replay(scenario: Scenario, planner: Planner, cfg: LogReplayConfig = LogReplayConfig(),
                        data_cfg: DataConfig | None = None,
                        follower: Any = None) -> EpisodeResult:
    """Drive the scenario's SDC with ``planner`` against the replayed log (module docstring).

    ``follower``: how the ego executes a plan (``follow(plan_world (T, 3), state (4,), dt) ->
    (T, 4)``); default :class:`~hpp.sim.follower.ExactFollower` for planners that set
    ``exact_execution = True`` (the log), else :class:`~hpp.sim.follower.BicycleFollower`.
    """
    from hpp.metrics.closed_loop import CLOSED_LOOP_SECONDS, closed_loop_statistics

    data_cfg = data_cfg or get_data_config("womd_planning")
    if follower is None:
        follower = ExactFollower() if getattr(planner, "exact_execution", False) else BicycleFollower()
    ego = int(scenario.sdc_index)
    start = episode_start(scenario, cfg, data_cfg)
    dt = float(scenario.dt) if scenario.dt > 0 else 0.1
    if start >= scenario.num_steps or not scenario.valid[ego, start]:
        raise ValueError(f"scenario {scenario.scenario_id}: the SDC is not valid at the start step {start}")
    last = scenario.num_steps - 1
    if cfg.max_steps is not None:
        last = min(last, start + int(cfg.max_steps))
    every = cfg.replan_every(dt)

    states = scenario.states.copy()
    valid = scenario.valid.copy()
    sim = dataclasses.replace(scenario, states=states, valid=valid)  # mutated in place below
    s0 = scenario.states[ego, start]
    state = np.array([s0[0], s0[1], s0[HEADING], math.hypot(s0[VX], s0[VY])])
    ego_dims = s0[[LENGTH, WIDTH]]
    boxes = scenario.states[..., [0, 1, HEADING, LENGTH, WIDTH]]  # (N, T, 5)
    others = scenario.valid.copy()
    others[ego] = False
    # Label artifacts: (agent, step) pairs whose box overlaps the *logged* ego box are ignored.
    log_overlap = boxes_overlap(boxes[ego], boxes.transpose(1, 0, 2)).T  # (N, T)
    log_overlap &= others & scenario.valid[ego][None]
    log_overlap[:, :start + 1] = False
    others &= ~log_overlap
    route = reference_path(scenario, ego, start, cfg.route_extension_m)

    executed = [state.copy()]
    plans: list[tuple[int, np.ndarray]] = []
    rollout, j, calls, plan_seconds = None, 0, 0, 0.0
    predicted = np.zeros(scenario.num_tracks, bool)
    first_collision = first_pred_collision = first_off_route = None
    collided_with = pred_collided_with = None
    at_fault = False
    t = start
    for t in range(start, last):
        if (t - start) % every == 0 or rollout is None or j >= len(rollout):
            tic = time.perf_counter()
            plan = np.asarray(planner.plan(sim, t, ego), np.float64)
            plan_seconds += time.perf_counter() - tic
            calls += 1
            plan_world = plan_in_world(plan, state[:3], planner.dt, dt, every)
            rollout, j = follower.follow(plan_world, state, dt), 0
            rows, _ = select_agents(sim, t, ego, data_cfg.num_agents)
            predicted[:] = False
            predicted[rows[1:][rows[1:] >= 0]] = True
            if cfg.record:
                plans.append((t, plan_world))
        state = rollout[j].copy()
        j += 1
        k = t + 1
        states[ego, k, POSITION_XY] = state[:2]
        states[ego, k, Z] = scenario.states[ego, k, Z] if scenario.valid[ego, k] else states[ego, t, Z]
        states[ego, k, BOX_SIZE] = s0[BOX_SIZE]
        states[ego, k, HEADING] = state[2]
        states[ego, k, VX] = state[3] * math.cos(state[2])
        states[ego, k, VY] = state[3] * math.sin(state[2])
        valid[ego, k] = True
        executed.append(state.copy())

        ego_box = np.array([state[0], state[1], state[2], ego_dims[0], ego_dims[1]])
        hit = boxes_overlap(ego_box, boxes[:, k]) & others[:, k]
        if hit.any():
            rows_hit = np.flatnonzero(hit)
            if first_collision is None:
                first_collision = k
                other = rows_hit[np.argmin(np.hypot(*(boxes[rows_hit, k, :2] - state[:2]).T))]
                collided_with = scenario.track_ids[other]
                at_fault = _at_fault(ego_box, state[3], scenario.states[other, k], cfg.at_fault_min_speed)
            if first_pred_collision is None and predicted[rows_hit].any():
                first_pred_collision = k
                pred_collided_with = scenario.track_ids[rows_hit[predicted[rows_hit]][0]]
        if first_off_route is None and distance_to_polyline(state[:2], route) > cfg.off_route_m:
            first_off_route = k
        if first_off_route is not None or first_pred_collision is not None:
            break
        if first_collision is not None and not cfg.continue_for_predicted:
            break

    executed_all = np.asarray(executed)
    ends = [x for x in (first_collision, first_off_route) if x is not None]
    end_all = min(ends) if ends else t + 1
    collision = first_collision is not None and first_collision <= end_all
    off_route = first_off_route is not None and first_off_route == end_all and not collision
    pred_ends = [x for x in (first_pred_collision, first_off_route) if x is not None]
    end_pred = min(pred_ends) if pred_ends else t + 1
    collision_pred = first_pred_collision is not None and first_pred_collision <= end_pred
    off_route_pred = first_off_route is not None and first_off_route == end_pred and not collision_pred
    if not cfg.continue_for_predicted and first_collision is not None and first_pred_collision is None:
        collision_pred, off_route_pred = None, None  # not simulated

    ex = executed_all[: end_all - start + 1]
    traj = ex[:, :3]
    log_steps = np.arange(start, scenario.num_steps)
    log = scenario.states[ego, log_steps][:, [0, 1, HEADING]].copy()
    log[~scenario.valid[ego, log_steps]] = np.nan
    stats = closed_loop_statistics(traj, log, collision, off_route, dt=dt, seconds=())
    errors = closed_loop_statistics(traj[1:] if len(traj) > 1 else traj, log[1:], collision, off_route,
                                    dt=dt, seconds=CLOSED_LOOP_SECONDS)
    # The expert over the same horizon (up to the simulation's last step), valid prefix only.
    log_window = log[: last - start + 1]
    log_ok = log_window[np.cumprod(np.isfinite(log_window[:, 0])).astype(bool)]
    expert = closed_loop_statistics(log_ok, log_ok, False, False, dt=dt, seconds=())

    end_reason = "collision" if collision else "off_route" if off_route else (
        "end_of_log" if end_all >= scenario.num_steps - 1 else "max_steps")
    record: dict[str, Any] = {
        "scenario_id": str(scenario.scenario_id), "source": str(scenario.source),
        "planner": getattr(planner, "name", type(planner).__name__),
        "replan_hz": float(cfg.replan_hz), "replan_every_steps": every,
        "start_index": start, "end_index": int(end_all), "duration_s": round((end_all - start) * dt, 6),
        "end_reason": end_reason,
        "success": float(not collision and not off_route),
        "collision": float(collision), "off_route": float(off_route),
        "collision_at_fault": float(collision and at_fault),
        "collision_step": first_collision if collision else None,
        "collided_with": collided_with if collision else None,
        "success_predicted": None if collision_pred is None else float(not collision_pred and not off_route_pred),
        "collision_predicted": None if collision_pred is None else float(collision_pred),
        "collided_with_predicted": pred_collided_with if collision_pred else None,
        "progress_m": stats["progress"], "acc": stats["acc"], "jerk": stats["jerk"], "lat_acc": stats["lat_acc"],
        "pos_err_3s": errors.get("l2_3s", float("nan")), "pos_err_5s": errors.get("l2_5s", float("nan")),
        "pos_err_8s": errors.get("l2_8s", float("nan")),
        "log_progress_m": expert["progress"], "log_acc": expert["acc"], "log_jerk": expert["jerk"],
        "log_lat_acc": expert["lat_acc"],
        "ignored_log_overlaps": int(log_overlap.any(1).sum()),
        "follower": getattr(follower, "name", type(follower).__name__),
        "planner_calls": calls, "plan_seconds": round(plan_seconds, 4),
    }
    return EpisodeResult(scenario_id=str(scenario.scenario_id), start_index=start, end_index=int(end_all),
                         executed=ex, stats=record, route=route, plans=plans)

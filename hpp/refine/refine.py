"""Entry points: :func:`refine_plan` (explicit tensors) and :func:`refine_batch` (HPPBatch).

Pipeline: field sources from the hybrid predictions (:mod:`hpp.refine.fields`) -> path or
motion least-squares problem (:mod:`hpp.refine.problems`) -> batched Levenberg-Marquardt
(:mod:`hpp.refine.solver`; for the motion problem on the CPU its compiled counterpart
:mod:`hpp.refine.compiled`, see ``RefineConfig.solver_backend``) -> never-worse check and
fallback -> implicit gradient.

Cost: when nothing requires grad the whole refinement runs under ``torch.inference_mode`` (the
returned tensors are ordinary ones); the solver itself never builds the dense Jacobian, which is
formed only for the implicit backward.

Differentiability: the solver runs without autograd; when any input or weight requires grad,
the solution is re-attached by one Newton step at the optimum, ``x_out = x* + (dx - dx.detach())``
with ``dx = -H^-1 grad_x C(x*, theta)`` (H detached): its value is x* and its gradient is the
implicit-function-theorem gradient ``-H^-1 d(grad_x C)/d theta`` (H = J^T J for
``implicit_grad="gauss_newton"``, the exact Hessian for ``"exact"``). Variables sitting on a box
limit are held fixed in that step.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import torch

from hpp.refine import bicycle, compiled
from hpp.refine.config import WEIGHT_NAMES, RefineConfig
from hpp.refine.fields import build_field_sources
from hpp.refine.frenet import FrenetFrame
from hpp.refine.problems import MotionContext, MotionProblem, PathProblem
from hpp.refine.solver import levenberg_marquardt_normal


@dataclass(frozen=True)
class GridGeometry:
    """Where the occupancy grid sits (convention of :mod:`hpp.config`).

    Attributes:
        occupancy_frames: future step (1-based) of each occupancy frame.
        pixels_per_meter: grid resolution.
        ego_row, ego_col: the ego's cell.
    """
    occupancy_frames: tuple[int, ...] = (5, 10, 15, 20, 25, 30, 35, 40, 45, 50)
    pixels_per_meter: float = 2.0
    ego_row: int = 64
    ego_col: int = 64

    @classmethod
    def from_data_config(cls, data_cfg: Any) -> "GridGeometry":
        """From a :class:`hpp.config.DataConfig`."""
        return cls(tuple(data_cfg.occupancy_frames), float(data_cfg.pixels_per_meter),
                   int(data_cfg.ego_row), int(data_cfg.ego_col))


@dataclass
class RefineCounter:
    """Running totals over calls (pass the same instance to every :func:`refine_plan`)."""
    calls: int = 0
    samples: int = 0
    fallbacks: int = 0


@dataclass
class RefineResult:
    """Output of :func:`refine_plan`.

    Attributes:
        plan: ``(B, T, C)`` refined plan, C as the input (2: xy, 3: xy + heading); the input
            plan where ``fallback``.
        controls: ``(B, T, 2)`` [a, delta] of the motion problem (the warm start where
            ``fallback``), ``None`` for the path problem.
        initial_cost: ``(B,)`` total cost of the input (the warm start for the motion problem).
        final_cost: ``(B,)`` total cost of the returned plan (= initial_cost where fallback).
        iterations: ``(B,)`` int64 solver iterations.
        converged: ``(B,)`` bool, the solver met its tolerance.
        fallback: ``(B,)`` bool, the network plan was returned (non-finite solve, or no
            improvement possible because the start was non-finite).
        sanitized: ``(B,)`` bool, non-finite predictions/scores/occupancy were ignored.
    """
    plan: torch.Tensor
    controls: torch.Tensor | None
    initial_cost: torch.Tensor
    final_cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    fallback: torch.Tensor
    sanitized: torch.Tensor = field(default=None)  # type: ignore[assignment]

    @property
    def num_fallback(self) -> int:
        """How many samples fell back to the network plan."""
        return int(self.fallback.sum().item())


def _weights(cfg: RefineConfig, overrides: Mapping[str, torch.Tensor | float] | None, B: int,
             dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    """``(B,)`` tensor per weight name: the configured values, replaced by ``overrides``."""
    overrides = dict(overrides or {})
    unknown = set(overrides) - set(WEIGHT_NAMES)
    if unknown:
        raise KeyError(f"unknown weights {sorted(unknown)}; choose from {WEIGHT_NAMES}")
    # The plain numbers in one tensor (one op instead of one per weight).
    numbers = [float(overrides.get(name, cfg.weight(name)))
               if not isinstance(overrides.get(name), torch.Tensor) else 0.0
               for name in WEIGHT_NAMES]
    rows = torch.tensor(numbers, dtype=dtype, device=device)[:, None].expand(-1, B).unbind(0)
    out = dict(zip(WEIGHT_NAMES, rows))
    for name, value in overrides.items():
        if isinstance(value, torch.Tensor):
            w = value.to(dtype=dtype, device=device)
            out[name] = w.expand(B) if w.dim() == 0 else w.reshape(B)
    return out


def _initial_state(plan_xy: torch.Tensor, ego_status: torch.Tensor | None, cfg: RefineConfig):
    """``(B, 4)`` state, ``(B,)`` current acceleration and steering."""
    B = plan_xy.shape[0]
    plan_speed0 = plan_xy[:, 0].norm(dim=-1) / cfg.dt
    if ego_status is None:
        speed, accel, yaw_rate = plan_speed0, torch.zeros_like(plan_speed0), \
            torch.zeros_like(plan_speed0)
    else:
        if ego_status.shape != (B, 5):
            raise ValueError(f"ego_status must be (B, 5), got {tuple(ego_status.shape)}")
        es = ego_status.to(plan_xy.dtype)
        ok = torch.isfinite(es).all(-1)
        speed = torch.where(ok, es[:, 2].clamp_min(0.0), plan_speed0)
        accel = torch.where(ok, es[:, 3], torch.zeros_like(speed))
        yaw_rate = torch.where(ok, es[:, 4], torch.zeros_like(speed))
    moving = speed > 1.0
    steer = torch.where(moving, torch.atan(cfg.wheelbase * yaw_rate / speed.clamp_min(1.0)),
                        torch.zeros_like(speed)).clamp(-cfg.max_steer, cfg.max_steer)
    accel = accel.clamp(cfg.min_accel, cfg.max_accel)
    zero = torch.zeros_like(speed)
    return torch.stack((zero, zero, zero, speed), -1), accel, steer


def _implicit_step(problem, x_star: torch.Tensor, jacobian: torch.Tensor,
                   mode: str) -> torch.Tensor:
    """``dx`` whose value is ~0 and whose gradient is the implicit one (see module doc)."""
    lower, upper = problem.lower, problem.upper
    free = torch.ones_like(x_star, dtype=torch.bool)
    if lower is not None:
        free &= (x_star > lower + 1e-6) & (x_star < upper - 1e-6)
    n = x_star.shape[1]
    eye = torch.eye(n, dtype=x_star.dtype, device=x_star.device)
    H_gn = jacobian.transpose(1, 2) @ jacobian
    if mode == "exact":
        x_req = x_star.detach().requires_grad_(True)
        with torch.enable_grad():
            r = problem.residuals(x_req)
            cost = 0.5 * (r * r).sum()
            g = torch.autograd.grad(cost, x_req, create_graph=True)[0]              # (B, n)
            basis = eye[:, None, :].expand(n, x_star.shape[0], n)
            rows = torch.autograd.grad(g, x_req, grad_outputs=basis, is_grads_batched=True,
                                       retain_graph=True)[0]                      # (n, B, n)
        H = rows.detach().permute(1, 0, 2)
        H = 0.5 * (H + H.transpose(1, 2))
    else:
        r = problem.residuals(x_star.detach())
        g = (jacobian.transpose(1, 2) @ r[..., None]).squeeze(-1)
        H = H_gn
    mask = free[:, :, None] & free[:, None, :]
    H = torch.where(mask, H, eye.expand_as(H)) + 1e-9 * eye
    chol, info = torch.linalg.cholesky_ex(H)
    # An indefinite exact Hessian (not a strict minimum) falls back to Gauss-Newton.
    H_safe = torch.where(mask, H_gn, eye.expand_as(H_gn)) + 1e-6 * eye
    chol_gn, _ = torch.linalg.cholesky_ex(H_safe)
    chol = torch.where((info == 0)[:, None, None], chol, chol_gn)
    g = torch.where(free, g, torch.zeros_like(g))
    dx = -torch.cholesky_solve(g[..., None], chol.detach()).squeeze(-1)
    return dx - dx.detach()


def use_compiled_solver(cfg: RefineConfig, device: torch.device) -> bool:
    """Whether :func:`refine_plan` runs the compiled solver (see
    ``RefineConfig.solver_backend``); ``"compiled"`` without numba raises."""
    if cfg.solver_backend == "compiled":
        if not compiled.available():
            raise RuntimeError("solver_backend='compiled' needs numba (pip install numba)")
        return True
    return (cfg.solver_backend == "auto" and cfg.problem == "motion" and device.type == "cpu"
            and compiled.available())


def build_problem(plan: torch.Tensor, predictions: torch.Tensor | None,
                  scores: torch.Tensor | None, agent_valid: torch.Tensor | None,
                  occupancy: torch.Tensor | None, route: torch.Tensor | None,
                  route_valid: torch.Tensor | None, route_speed_limit: torch.Tensor | None,
                  route_stop_s: torch.Tensor | None, route_stop_valid: torch.Tensor | None,
                  ego_status: torch.Tensor | None, cfg: RefineConfig, grid: GridGeometry,
                  weights: Mapping[str, torch.Tensor | float] | None = None):
    """The least-squares problem :func:`refine_plan` solves (arguments as there).

    Returns ``(problem, sources, weights)``: a :class:`PathProblem` or :class:`MotionProblem`,
    the :class:`hpp.refine.fields.FieldSources` and the weight tensors by name.
    """
    B, T, C = plan.shape
    dtype, device = plan.dtype, plan.device
    plan_xy = plan[..., :2]
    w = _weights(cfg, weights, B, dtype, device)
    sources = build_field_sources(plan_xy.detach(), cfg, predictions, scores, agent_valid,
                                  occupancy, grid.occupancy_frames, grid.pixels_per_meter,
                                  grid.ego_row, grid.ego_col)
    initial_state, accel0, steer0 = _initial_state(plan_xy.detach(), ego_status, cfg)
    if cfg.problem == "path":
        problem = PathProblem(plan_xy, sources, w, initial_state[:, 3], cfg)
    else:
        frenet = None
        if route is not None and route.shape[1] > 0:
            if route_valid is None:
                route_valid = torch.ones(route.shape[:2], dtype=torch.bool, device=device)
            frenet = FrenetFrame(route.to(dtype), route_valid, None if route_speed_limit is None
                                 else route_speed_limit.to(dtype))
        if route_stop_s is None or route_stop_valid is None:
            stop_s = torch.zeros(B, dtype=dtype, device=device)
            stop_valid = torch.zeros(B, dtype=torch.bool, device=device)
        else:
            stop_valid = route_stop_valid.bool() & torch.isfinite(route_stop_s)
            stop_s = torch.where(stop_valid, route_stop_s.to(dtype), torch.zeros_like(stop_valid,
                                                                                      dtype=dtype))
        plan_states = bicycle.states_from_positions(plan_xy.detach(), initial_state, cfg.dt)
        ctx = MotionContext(initial_state, accel0, steer0, plan_xy, plan_states[..., 3], frenet,
                            stop_s, stop_valid, plan_states)
        problem = MotionProblem(ctx, sources, w, cfg)
    return problem, sources, w


def refine_plan(plan: torch.Tensor,
                predictions: torch.Tensor | None = None,
                scores: torch.Tensor | None = None,
                agent_valid: torch.Tensor | None = None,
                occupancy: torch.Tensor | None = None,
                route: torch.Tensor | None = None,
                route_valid: torch.Tensor | None = None,
                route_speed_limit: torch.Tensor | None = None,
                route_stop_s: torch.Tensor | None = None,
                route_stop_valid: torch.Tensor | None = None,
                ego_status: torch.Tensor | None = None,
                cfg: RefineConfig = RefineConfig(),
                grid: GridGeometry = GridGeometry(),
                weights: Mapping[str, torch.Tensor | float] | None = None,
                counter: RefineCounter | None = None) -> RefineResult:
    """Refine the network plan with hybrid-prediction guidance (paper eq. 15).

    Args:
        plan: ``(B, T, 2)`` xy or ``(B, T, 3)`` [x, y, heading], ego frame, steps 1..T
            (dt = ``cfg.dt``). Must be finite (a NaN plan has nothing to fall back to: raises).
        predictions: ``(B, N_A, M, T_pred, 2)`` marginal mode means; slot 0 (the ego) is ignored.
        scores: ``(B, N_A, M)`` mode probabilities or logits (``cfg.scores_are_logits``).
        agent_valid: ``(B, N_A)`` bool.
        occupancy: ``(B, T_occ, H, W)`` joint occupancy probabilities (grid: ``grid``).
        route: ``(B, R, 5)`` [x, y, heading, curvature, s]; route_valid ``(B, R)`` bool;
            route_speed_limit ``(B, R)`` m/s (0 = unknown).
        route_stop_s: ``(B,)`` red-light stop line arc length; route_stop_valid ``(B,)`` bool.
        ego_status: ``(B, 5)`` [vx, vy, speed, acceleration, yaw_rate]; initial state of the
            MPC (``None``: speed from the plan's first step, no acceleration/yaw rate).
        cfg: :class:`RefineConfig`.
        grid: :class:`GridGeometry` of the occupancy.
        weights: overrides of the cost weights by name (:data:`hpp.refine.config.WEIGHT_NAMES`),
            scalars or ``(B,)`` tensors; tensors may require grad (learned weights).
        counter: optional running totals to update.
    Returns:
        :class:`RefineResult`. Any missing input just drops its cost terms.
    """
    if plan.dim() != 3 or plan.shape[-1] not in (2, 3) or plan.shape[1] < 1:
        raise ValueError(f"plan must be (B, T, 2) or (B, T, 3) with T >= 1, got "
                         f"{tuple(plan.shape)}")
    if not torch.isfinite(plan).all():
        raise ValueError("plan contains non-finite values; there is no plan to fall back to")
    if not plan.is_floating_point():
        plan = plan.float()
    inputs = (plan, predictions, scores, occupancy, route, ego_status,
              *((weights or {}).values()))
    wants_grad = torch.is_grad_enabled() and any(
        isinstance(t, torch.Tensor) and t.requires_grad for t in inputs)
    if plan.shape[0] == 0:          # nothing to refine (e.g. an empty last batch)
        empty = plan.new_zeros(0)
        result = RefineResult(plan=plan.clone(), controls=plan.new_zeros(0, plan.shape[1], 2)
                              if cfg.problem == "motion" else None, initial_cost=empty,
                              final_cost=empty.clone(), iterations=empty.long(),
                              converged=empty.bool(), fallback=empty.bool(),
                              sanitized=empty.bool())
    elif wants_grad:
        result = _refine(plan, predictions, scores, agent_valid, occupancy, route, route_valid,
                         route_speed_limit, route_stop_s, route_stop_valid, ego_status, cfg, grid,
                         weights, needs_grad=cfg.implicit_grad != "none")
    else:
        # Nothing can carry a gradient: skip autograd bookkeeping altogether (cheaper per op),
        # then hand back ordinary tensors (inference tensors reject later in-place updates).
        with torch.inference_mode():
            result = _refine(plan, predictions, scores, agent_valid, occupancy, route,
                             route_valid, route_speed_limit, route_stop_s, route_stop_valid,
                             ego_status, cfg, grid, weights, needs_grad=False)
        result = RefineResult(**{k: None if v is None else v.clone()
                                 for k, v in vars(result).items()})
    if counter is not None:
        counter.calls += 1
        counter.samples += plan.shape[0]
        counter.fallbacks += int(result.fallback.sum().item())
    return result


def _refine(plan, predictions, scores, agent_valid, occupancy, route, route_valid,
            route_speed_limit, route_stop_s, route_stop_valid, ego_status, cfg, grid, weights,
            needs_grad: bool) -> RefineResult:
    """Body of :func:`refine_plan` (arguments as there; ``plan`` already validated)."""
    B, T, C = plan.shape
    problem, sources, w = build_problem(plan, predictions, scores, agent_valid, occupancy, route,
                                        route_valid, route_speed_limit, route_stop_s,
                                        route_stop_valid, ego_status, cfg, grid, weights)
    x0 = problem.initial_variables()
    solver_args = cfg.solver_kwargs()
    if use_compiled_solver(cfg, x0.device):
        sol = compiled.solve_motion(problem, x0, **solver_args)
    else:
        sol = levenberg_marquardt_normal(problem.normal_equations, x0, lower=problem.lower,
                                         upper=problem.upper, **solver_args)
    x_star = sol.x
    x_out = x_star
    if needs_grad:
        # The dense Jacobian is only needed here (training), never inside the solver.
        _, jacobian = problem.residuals_and_jacobian(x_star)
        x_out = x_star + _implicit_step(problem, x_star, jacobian, cfg.implicit_grad)
    refined = problem.plan(x_out)                                           # (B, T, 3)
    out_ok = torch.isfinite(refined.detach()).flatten(1).all(-1)
    # Never worse, never NaN: keep the network plan unless the solve is finite and no worse.
    fallback = ~(sol.finite & out_ok & (sol.cost <= sol.initial_cost))
    if C == 2:
        refined = refined[..., :2]
    safe_refined = torch.where(out_ok[:, None, None], refined, torch.zeros_like(refined))
    plan_out = torch.where(fallback[:, None, None], plan, safe_refined)
    controls = None
    if cfg.problem == "motion":
        u = x_out.reshape(B, T, 2)
        controls = torch.where(fallback[:, None, None], x0.reshape(B, T, 2),
                               torch.nan_to_num(u))
    initial_cost = torch.nan_to_num(sol.initial_cost, nan=float("inf"))
    final_cost = torch.where(fallback, initial_cost, sol.cost)
    return RefineResult(plan=plan_out, controls=controls, initial_cost=initial_cost,
                        final_cost=final_cost, iterations=sol.iterations,
                        converged=sol.converged, fallback=fallback, sanitized=sources.sanitized)


def _get(container: Any, name: str) -> Any:
    if isinstance(container, Mapping):
        return container.get(name)
    return getattr(container, name, None)


def refine_batch(plan: torch.Tensor, model_output_like: Any, batch: Any, data_cfg: Any,
                 cfg: RefineConfig = RefineConfig(), **kwargs: Any) -> RefineResult:
    """:func:`refine_plan` with the context taken from an :class:`hpp.data.batch.HPPBatch`.

    Args:
        plan: ``(B, T, 2|3)`` network plan.
        model_output_like: mapping or object with ``predictions (B, N_A, M, T, 2)``,
            ``scores (B, N_A, M)`` and ``occupancy (B, T_occ, H, W)`` (any may be missing).
        batch: the HPPBatch (agent_valid, route*, ego_status are used).
        data_cfg: the batch's :class:`hpp.config.DataConfig` (grid geometry; dt is taken
            from it, overriding ``cfg.dt``).
        kwargs: passed on (``weights``, ``counter``).
    """
    cfg = cfg.with_(dt=float(data_cfg.dt))
    return refine_plan(plan, _get(model_output_like, "predictions"),
                       _get(model_output_like, "scores"), batch.agent_valid,
                       _get(model_output_like, "occupancy"), batch.route, batch.route_valid,
                       batch.route_speed_limit, batch.route_stop_s, batch.route_stop_valid,
                       batch.ego_status, cfg, GridGeometry.from_data_config(data_cfg), **kwargs)

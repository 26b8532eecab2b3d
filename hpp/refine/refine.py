"""Entry points: :func:`refine_plan` (a plan and its :class:`RefineContext`) and :func:`refine_batch`
(the context read from an HPPBatch and the network's predictions).

Pipeline: a :class:`hpp.refine.context.RefineContext` -> field sources from the hybrid
predictions (:mod:`hpp.refine.fields`) -> path or motion least-squares problem
(:mod:`hpp.refine.problems`) -> batched Levenberg-Marquardt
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

from hpp.refine import compiled
from hpp.refine.config import RefineConfig
from hpp.refine.context import GridGeometry, RefineContext
from hpp.refine.problems import build_problem
from hpp.refine.solver import levenberg_marquardt_normal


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


def _implicit_step(problem, x_star: torch.Tensor, jacobian: torch.Tensor, mode: str) -> torch.Tensor:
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
            g = torch.autograd.grad(cost, x_req, create_graph=True)[0]  # (B, n)
            basis = eye[:, None, :].expand(n, x_star.shape[0], n)
            rows = torch.autograd.grad(g, x_req, grad_outputs=basis, is_grads_batched=True, retain_graph=True)[
                0
            ]  # (n, B, n)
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
    return cfg.solver_backend == "auto" and cfg.problem == "motion" and device.type == "cpu" and compiled.available()


def refine_plan(
    plan: torch.Tensor,
    context: RefineContext | None = None,
    cfg: RefineConfig = RefineConfig(),
    grid: GridGeometry = GridGeometry(),
    weights: Mapping[str, torch.Tensor | float] | None = None,
    counter: RefineCounter | None = None,
) -> RefineResult:
    """Refine the network plan with hybrid-prediction guidance (paper eq. 15).

    Args:
        plan: ``(B, T, 2)`` xy or ``(B, T, 3)`` [x, y, heading], ego frame, steps 1..T
            (dt = ``cfg.dt``). Must be finite (a NaN plan has nothing to fall back to: raises).
        context: the predictions and the scene (:class:`RefineContext`); ``None`` or a missing
            field drops its cost terms.
        cfg: :class:`RefineConfig`.
        grid: :class:`GridGeometry` of the occupancy.
        weights: overrides of the cost weights by name (:data:`hpp.refine.config.WEIGHT_NAMES`),
            scalars or ``(B,)`` tensors; tensors may require grad (learned weights).
        counter: optional running totals to update.
    Returns:
        :class:`RefineResult`.
    """
    if plan.dim() != 3 or plan.shape[-1] not in (2, 3) or plan.shape[1] < 1:
        raise ValueError(f"plan must be (B, T, 2) or (B, T, 3) with T >= 1, got {tuple(plan.shape)}")
    if not torch.isfinite(plan).all():
        raise ValueError("plan contains non-finite values; there is no plan to fall back to")
    if not plan.is_floating_point():
        plan = plan.float()
    context = RefineContext() if context is None else context
    inputs = (plan, *context.tensors(), *((weights or {}).values()))
    wants_grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad for t in inputs)
    if plan.shape[0] == 0:  # nothing to refine (e.g. an empty last batch)
        empty = plan.new_zeros(0)
        result = RefineResult(
            plan=plan.clone(),
            controls=plan.new_zeros(0, plan.shape[1], 2) if cfg.problem == "motion" else None,
            initial_cost=empty,
            final_cost=empty.clone(),
            iterations=empty.long(),
            converged=empty.bool(),
            fallback=empty.bool(),
            sanitized=empty.bool(),
        )
    elif wants_grad:
        result = _refine(plan, context, cfg, grid, weights, needs_grad=cfg.implicit_grad != "none")
    else:
        # Nothing can carry a gradient: skip autograd bookkeeping altogether (cheaper per op),
        # then hand back ordinary tensors (inference tensors reject later in-place updates).
        with torch.inference_mode():
            result = _refine(plan, context, cfg, grid, weights, needs_grad=False)
        result = RefineResult(**{k: None if v is None else v.clone() for k, v in vars(result).items()})
    if counter is not None:
        counter.calls += 1
        counter.samples += plan.shape[0]
        counter.fallbacks += int(result.fallback.sum().item())
    return result


def _refine(
    plan: torch.Tensor, context: RefineContext, cfg: RefineConfig, grid: GridGeometry, weights, needs_grad: bool
) -> RefineResult:
    """Body of :func:`refine_plan` (arguments as there; ``plan`` already validated)."""
    B, T, C = plan.shape
    problem, sources, w = build_problem(plan, context, cfg, grid, weights)
    x0 = problem.initial_variables()
    solver_args = cfg.solver_kwargs()
    if use_compiled_solver(cfg, x0.device):
        sol = compiled.solve_motion(problem, x0, **solver_args)
    else:
        sol = levenberg_marquardt_normal(
            problem.normal_equations, x0, lower=problem.lower, upper=problem.upper, **solver_args
        )
    x_star = sol.x
    x_out = x_star
    if needs_grad:
        # The dense Jacobian is only needed here (training), never inside the solver.
        _, jacobian = problem.residuals_and_jacobian(x_star)
        x_out = x_star + _implicit_step(problem, x_star, jacobian, cfg.implicit_grad)
    refined = problem.plan(x_out)  # (B, T, 3)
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
        controls = torch.where(fallback[:, None, None], x0.reshape(B, T, 2), torch.nan_to_num(u))
    initial_cost = torch.nan_to_num(sol.initial_cost, nan=float("inf"))
    final_cost = torch.where(fallback, initial_cost, sol.cost)
    return RefineResult(
        plan=plan_out,
        controls=controls,
        initial_cost=initial_cost,
        final_cost=final_cost,
        iterations=sol.iterations,
        converged=sol.converged,
        fallback=fallback,
        sanitized=sources.sanitized,
    )


def refine_batch(
    plan: torch.Tensor, predictions: Any, batch: Any, data_cfg: Any, cfg: RefineConfig = RefineConfig(), **kwargs: Any
) -> RefineResult:
    """:func:`refine_plan` with the context taken from an :class:`hpp.data.batch.HPPBatch`.

    Args:
        plan: ``(B, T, 2|3)`` network plan.
        predictions: mapping or object with ``predictions (B, N_A, M, T, 2)``, ``scores
            (B, N_A, M)``, ``sigmas (B, N_A, M, T, 2)`` and ``occupancy (B, T_occ, H, W)`` (any
            may be missing), e.g. an :class:`hpp.inference.Prediction`.
        batch: the HPPBatch (agents now, route, ego status and size).
        data_cfg: the batch's :class:`hpp.config.DataConfig` (grid geometry, occupancy types;
            dt is taken from it, overriding ``cfg.dt``).
        kwargs: passed on (``weights``, ``counter``).
    """
    cfg = cfg.with_(dt=float(data_cfg.dt))
    context = RefineContext.from_batch(batch, predictions, tuple(int(t) for t in data_cfg.occupancy_types))
    return refine_plan(plan, context, cfg, GridGeometry.from_data_config(data_cfg), **kwargs)

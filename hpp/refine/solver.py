"""Batched Levenberg-Marquardt (damped Gauss-Newton) in pure torch.

Minimises ``C(x) = 1/2 ||r(x)||^2`` independently for each of ``B`` problems with ``n``
variables: every sample has its own damping, accepts a step only if it lowers its own cost
(so the result is never worse than the start), and stops on its own convergence; the loop
runs while any sample is active (one host sync per iteration, nothing else). Box limits are
enforced by projecting every trial point. The linear solves use a batched Cholesky
(``cholesky_ex``: a failed factorisation counts as a rejected step, it never raises).

No collective operations and no global state: safe under DDP (each rank solves its own
batch) and on any device.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

ResidualJacobianFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class SolverResult:
    """Outcome of :func:`levenberg_marquardt`.

    Attributes:
        x: ``(B, n)`` solution (the best point found; the start where nothing was accepted).
        cost: ``(B,)`` ``1/2 ||r||^2`` at x.
        initial_cost: ``(B,)`` cost at the (projected) start.
        iterations: ``(B,)`` int64 iterations each sample ran.
        converged: ``(B,)`` bool, stopped by the tolerance (not by the cap or stalling).
        finite: ``(B,)`` bool, the start and the solution have finite cost.
        jacobian: ``(B, N_r, n)`` Jacobian at x (for the implicit backward).
    """
    x: torch.Tensor
    cost: torch.Tensor
    initial_cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    finite: torch.Tensor
    jacobian: torch.Tensor


def _project(x: torch.Tensor, lower: torch.Tensor | None, upper: torch.Tensor | None):
    if lower is not None:
        x = torch.maximum(x, lower)
    if upper is not None:
        x = torch.minimum(x, upper)
    return x


def levenberg_marquardt(fn: ResidualJacobianFn, x0: torch.Tensor, *,
                        lower: torch.Tensor | None = None, upper: torch.Tensor | None = None,
                        max_iterations: int = 20, tolerance: float = 1e-6,
                        damping_init: float = 1e-3, damping_min: float = 1e-7,
                        damping_max: float = 1e7, damping_up: float = 10.0,
                        damping_down: float = 0.3) -> SolverResult:
    """Solve ``min_x 1/2 ||r(x)||^2`` per sample.

    Args:
        fn: ``x (B, n) -> (r (B, N_r), J (B, N_r, n))``, evaluated without autograd.
        x0: ``(B, n)`` start.
        lower, upper: ``(B, n)`` or ``(n,)`` box limits or ``None``.
        tolerance: a sample converges when an accepted step lowers its cost by less than
            ``tolerance`` relative to the cost, or moves x by less than ``tolerance * (1 + |x|)``,
            or its gradient is below ``tolerance * (1 + cost)``.
        damping_*: Marquardt damping ``(J^T J + lambda diag(J^T J) + 1e-9 I) dx = -J^T r``;
            lambda shrinks by ``damping_down`` after an accepted step and grows by
            ``damping_up`` after a rejected one; reaching ``damping_max`` stops the sample.
    """
    with torch.no_grad():
        x = _project(x0.detach().clone(), lower, upper)
        B, n = x.shape
        r, J = fn(x)
        cost = 0.5 * (r * r).sum(-1)
        finite0 = torch.isfinite(cost) & torch.isfinite(J).flatten(1).all(-1)
        initial_cost = cost.clone()
        lam = torch.full((B,), damping_init, dtype=x.dtype, device=x.device)
        active = finite0.clone()
        converged = torch.zeros(B, dtype=torch.bool, device=x.device)
        iterations = torch.zeros(B, dtype=torch.long, device=x.device)
        eye = torch.eye(n, dtype=x.dtype, device=x.device)
        for _ in range(max_iterations):
            if not bool(active.any()):
                break
            Jt = J.transpose(1, 2)
            H = Jt @ J
            g = (Jt @ r[..., None]).squeeze(-1)
            # A tiny gradient means we already sit at a stationary point.
            g_proj = g
            if lower is not None:
                g_proj = torch.where((x <= lower) & (g > 0), torch.zeros_like(g), g_proj)
            if upper is not None:
                g_proj = torch.where((x >= upper) & (g < 0), torch.zeros_like(g), g_proj)
            flat = g_proj.norm(dim=-1) <= tolerance * (1.0 + cost)
            converged |= active & flat
            active &= ~flat
            # Projected Newton: variables on a limit whose gradient points outwards are held
            # (their rows/columns removed); the others take the damped Gauss-Newton step.
            held = torch.zeros_like(x, dtype=torch.bool)
            if lower is not None:
                held |= (x <= lower) & (g > 0)
            if upper is not None:
                held |= (x >= upper) & (g < 0)
            free = ~held
            diag = torch.diagonal(H, dim1=1, dim2=2)
            A = H + (lam[:, None] * diag)[..., None] * eye + 1e-9 * eye
            keep = active[:, None, None] & free[:, :, None] & free[:, None, :]
            A = torch.where(keep, A, eye.expand_as(A))
            chol, info = torch.linalg.cholesky_ex(A)
            g_free = torch.where(free, g, torch.zeros_like(g))
            step = -torch.cholesky_solve(g_free[..., None], chol).squeeze(-1)
            ok_solve = (info == 0) & torch.isfinite(step).all(-1)
            step = torch.where(ok_solve[:, None], step, torch.zeros_like(step))
            x_new = _project(x + step, lower, upper)
            r_new, J_new = fn(x_new)
            cost_new = 0.5 * (r_new * r_new).sum(-1)
            ok_new = torch.isfinite(cost_new) & torch.isfinite(J_new).flatten(1).all(-1)
            accept = active & ok_solve & ok_new & (cost_new < cost)
            iterations += active.long()
            moved = (x_new - x).norm(dim=-1)
            decrease = cost - cost_new
            small = (decrease <= tolerance * cost.abs()) | \
                (moved <= tolerance * (1.0 + x.norm(dim=-1)))
            x = torch.where(accept[:, None], x_new, x)
            r = torch.where(accept[:, None], r_new, r)
            J = torch.where(accept[:, None, None], J_new, J)
            cost = torch.where(accept, cost_new, cost)
            lam = torch.where(accept, lam * damping_down, lam * damping_up).clamp(damping_min,
                                                                                 damping_max)
            done = accept & small
            converged |= done
            stalled = active & ~accept & (lam >= damping_max)
            active &= ~(done | stalled)
        finite = finite0 & torch.isfinite(cost) & torch.isfinite(x).all(-1)
    return SolverResult(x=x, cost=cost, initial_cost=initial_cost, iterations=iterations,
                        converged=converged, finite=finite, jacobian=J)

"""Batched Levenberg-Marquardt (damped Gauss-Newton) in pure torch.

Minimises ``C(x) = 1/2 ||r(x)||^2`` independently for each of ``B`` problems with ``n``
variables: every sample has its own damping, accepts a step only if it lowers its own cost
(so the result is never worse than the start), and stops on its own convergence; the loop
runs while any sample is active (one host sync per iteration, nothing else). Box limits are
enforced by projecting every trial point. The linear solves use a batched Cholesky
(``cholesky_ex``: a failed factorisation counts as a rejected step, it never raises). The
per-sample bookkeeping runs on the host from one small transfer per iteration (see
:func:`levenberg_marquardt_normal`).

The core, :func:`levenberg_marquardt_normal`, works on the *normal equations*: the problem
returns the cost, the gradient ``g = J^T r`` and the Gauss-Newton matrix ``H = J^T J`` directly,
so structured problems (:mod:`hpp.refine.problems`) never build the dense ``(B, N_r, n)``
Jacobian. :func:`levenberg_marquardt` is the same solver for a plain ``x -> (r, J)`` function.

No collective operations and no global state: safe under DDP (each rank solves its own
batch) and on any device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

ResidualJacobianFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
#: ``x (B, n) -> (cost (B,), g (B, n), H (B, n, n))``.
NormalEquationsFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


@dataclass
class SolverResult:
    """Outcome of :func:`levenberg_marquardt` / :func:`levenberg_marquardt_normal`.

    Attributes:
        x: ``(B, n)`` solution (the best point found; the start where nothing was accepted).
        cost: ``(B,)`` ``1/2 ||r||^2`` at x.
        initial_cost: ``(B,)`` cost at the (projected) start.
        iterations: ``(B,)`` int64 iterations each sample ran.
        converged: ``(B,)`` bool, stopped by the tolerance (not by the cap or stalling).
        finite: ``(B,)`` bool, the start and the solution have finite cost.
    """

    x: torch.Tensor
    cost: torch.Tensor
    initial_cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    finite: torch.Tensor


def _project(x: torch.Tensor, lower: torch.Tensor | None, upper: torch.Tensor | None):
    if lower is not None:
        x = torch.maximum(x, lower)
    if upper is not None:
        x = torch.minimum(x, upper)
    return x


def _finite_rows(x: torch.Tensor, inf: torch.Tensor) -> torch.Tensor:
    """``(B,)`` all entries of the ``(B, m)`` rows are finite (NaN fails ``<``)."""
    return x.abs().amax(-1) < inf


def _to_device(a: np.ndarray, device: torch.device) -> torch.Tensor:
    """A host array as a tensor on ``device`` (no copy on the CPU)."""
    t = torch.from_numpy(a)
    return t if device.type == "cpu" else t.to(device)


def _select(mask_t: torch.Tensor | None, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """Per-sample ``new if mask else old`` (``mask_t``: the mask on the device, or ``None``
    when every sample takes ``new``, which needs no tensor op)."""
    if mask_t is None:
        return new
    return torch.where(mask_t.view((-1,) + (1,) * (new.dim() - 1)), new, old)


def levenberg_marquardt_normal(
    fn: NormalEquationsFn,
    x0: torch.Tensor,
    *,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    max_iterations: int = 20,
    tolerance: float = 1e-6,
    damping_init: float = 1e-3,
    damping_min: float = 1e-7,
    damping_max: float = 1e7,
    damping_up: float = 10.0,
    damping_down: float = 0.3,
) -> SolverResult:
    """Solve ``min_x C(x)`` per sample from the normal equations.

    Args:
        fn: ``x (B, n) -> (cost (B,), g (B, n), H (B, n, n))`` with ``g = J^T r`` and
            ``H = J^T J``, evaluated without autograd (see :data:`NormalEquationsFn`).
        x0: ``(B, n)`` start.
        lower, upper: ``(B, n)`` or ``(n,)`` box limits or ``None``.
        tolerance: a sample converges when an accepted step lowers its cost by less than
            ``tolerance`` relative to the cost, or moves x by less than ``tolerance * (1 + |x|)``,
            or its projected gradient is below ``tolerance * (1 + cost)``.
        damping_*: Marquardt damping ``(H + lambda diag(H) + 1e-9 I) dx = -g``; lambda shrinks
            by ``damping_down`` after an accepted step and grows by ``damping_up`` after a
            rejected one; reaching ``damping_max`` stops the sample.
    Returns:
        :class:`SolverResult`.

    Work split: the matrices (projection, damping, Cholesky, the problem's evaluation) stay on
    the device; the per-sample control logic (stationarity, acceptance, damping, stopping)
    works on ``(B,)`` scalars, so it runs on the host from one transfer of those scalars per
    iteration (the iteration's only synchronisation). The decisions are those of a device-side
    implementation: the same float comparisons in the same dtype. For small batches this
    removes most of the per-iteration tensor ops, which dominate there.
    """
    with torch.no_grad():
        x = _project(x0.detach(), lower, upper)
        B, n = x.shape
        dtype, device = x.dtype, x.device
        np_dtype = torch.empty((), dtype=dtype).numpy().dtype
        # 0-dim constants: a Python number as an operand costs a tensor construction per op.
        inf = torch.tensor(float("inf"), dtype=dtype, device=device)
        zero = torch.zeros((), dtype=dtype, device=device)
        # Pivot added for held variables (see below): far above any sane H, far below overflow.
        held_pivot = torch.tensor(1e30, dtype=dtype, device=device)
        jitter = torch.tensor(1e-9, dtype=dtype, device=device)
        tol, down, up = (np_dtype.type(v) for v in (tolerance, damping_down, damping_up))
        lam_min, lam_max = np_dtype.type(damping_min), np_dtype.type(damping_max)
        cost_t, g, H = fn(x)
        diag = H.diagonal(dim1=1, dim2=2)
        # diag(J^T J) is finite iff every entry of J is, so it stands in for the Jacobian; a
        # sum of finite numbers is finite (short of overflow), so one sum checks a whole row.
        host = torch.stack((cost_t, g.sum(-1) + diag.sum(-1))).cpu().numpy()
        cost, finite0 = host[0].copy(), np.isfinite(host).all(0)
        initial_cost = cost_t
        lam = np.full(B, damping_init, dtype=np_dtype)
        active = finite0.copy()
        converged = np.zeros(B, dtype=bool)
        iterations = np.zeros(B, dtype=np.int64)
        x_norm = torch.linalg.vector_norm(x, dim=-1)
        lo = None if lower is None else lower.expand_as(x)
        hi = None if upper is None else upper.expand_as(x)
        for _ in range(max_iterations):
            if not active.any():
                break
            # Projected Newton: variables on a limit whose gradient points outwards are held
            # (their gradient zeroed and a huge pivot added to their diagonal, so their step is
            # 0 up to ~1e-30 relative and they decouple from the others: the free block's factor
            # changes by O(|H|^2 / 1e30), far below rounding; this equals replacing their
            # rows/columns by the identity, without masking the whole matrix); the others
            # take the damped Gauss-Newton step. Finished samples are held entirely. The
            # projected gradient doubles as the stationarity test.
            held = None
            if lo is not None:
                held = (x <= lo) & (g > zero)
            if hi is not None:
                out = (x >= hi) & (g < zero)
                held = out if held is None else held.logical_or_(out)
            if not active.all():
                inactive = ~_to_device(active, device)[:, None]
                held = inactive.expand(B, n) if held is None else held | inactive
            # Marquardt damping: (1 + lambda) H_ii + 1e-9 on the diagonal.
            shift = torch.addcmul(jitter, _to_device(lam, device)[:, None], diag)
            if held is None:
                g_free = g
            else:
                g_free = torch.where(held, zero, g)
                shift = torch.where(held, held_pivot, shift)
            A = H.clone()
            A.diagonal(dim1=1, dim2=2).add_(shift)
            # Upper factor: A is symmetric, so the row-major upper triangle is LAPACK's
            # column-major lower one and cholesky_ex needs no transposed copy.
            U, info = torch.linalg.cholesky_ex(A, upper=True)
            step = torch.linalg.solve_triangular(
                U, torch.linalg.solve_triangular(U.mT, g_free[..., None], upper=False), upper=True
            )[..., 0]
            # A finite positive definite factor of a finite system gives a finite step; a failed
            # factorisation (info > 0) is a rejected step whatever it left in U.
            x_new = _project(x - step, lower, upper)
            cost_new_t, g_new, H_new = fn(x_new)
            diag_new = H_new.diagonal(dim1=1, dim2=2)
            x_norm_new = torch.linalg.vector_norm(x_new, dim=-1)
            norms = torch.linalg.vector_norm(torch.stack((g_free, x_new - x)), dim=-1)  # (2, B)
            stats = torch.cat(
                (norms, torch.stack((info.to(dtype), cost_new_t, torch.cat((g_new, diag_new), -1).sum(-1), x_norm)))
            )
            g_norm, moved, info_h, cost_new, derivative_sum, x_norm_h = stats.cpu().numpy()
            # --- per-sample control logic (host; new arrays, as the device tensors made from
            # them share their memory) ---
            flat = g_norm <= tol * (1 + cost)
            converged = converged | (active & flat)
            active = active & ~flat
            # cost_new < cost is False for a NaN cost.
            accept = active & (info_h == 0) & (cost_new < cost) & np.isfinite(derivative_sum)
            iterations = iterations + active
            small = (cost - cost_new <= tol * cost) | (moved <= tol * (1 + x_norm_h))  # cost >= 0
            cost = np.where(accept, cost_new, cost)
            lam = np.minimum(np.maximum(np.where(accept, lam * down, lam * up), lam_min), lam_max)
            done = accept & small
            converged = converged | done
            active = active & ~(done | (~accept & (lam >= lam_max)))
            # --- accepted points (no tensor op when all or none are accepted) ---
            if accept.any():
                accept_t = None if accept.all() else _to_device(accept, device)
                x = _select(accept_t, x_new, x)
                g = _select(accept_t, g_new, g)
                H = _select(accept_t, H_new, H)
                cost_t = _select(accept_t, cost_new_t, cost_t)
                x_norm = _select(accept_t, x_norm_new, x_norm)
                diag = H.diagonal(dim1=1, dim2=2)
        finite = torch.from_numpy(finite0.copy()).to(device) & (cost_t.abs() < inf) & _finite_rows(x, inf)
    return SolverResult(
        x=x,
        cost=cost_t,
        initial_cost=initial_cost,
        iterations=torch.from_numpy(iterations.copy()).to(device),
        converged=torch.from_numpy(converged.copy()).to(device),
        finite=finite,
    )


def levenberg_marquardt(
    fn: ResidualJacobianFn,
    x0: torch.Tensor,
    *,
    lower: torch.Tensor | None = None,
    upper: torch.Tensor | None = None,
    max_iterations: int = 20,
    tolerance: float = 1e-6,
    damping_init: float = 1e-3,
    damping_min: float = 1e-7,
    damping_max: float = 1e7,
    damping_up: float = 10.0,
    damping_down: float = 0.3,
) -> SolverResult:
    """Solve ``min_x 1/2 ||r(x)||^2`` per sample for a residual/Jacobian function.

    Args:
        fn: ``x (B, n) -> (r (B, N_r), J (B, N_r, n))``, evaluated without autograd.
        Other arguments: as :func:`levenberg_marquardt_normal` (``H = J^T J``, ``g = J^T r``).
    Returns:
        :class:`SolverResult`.
    """

    def normal_equations(x: torch.Tensor):
        r, J = fn(x)
        Jt = J.transpose(1, 2)
        return 0.5 * (r * r).sum(-1), (Jt @ r[..., None])[..., 0], Jt @ J

    return levenberg_marquardt_normal(
        normal_equations,
        x0,
        lower=lower,
        upper=upper,
        max_iterations=max_iterations,
        tolerance=tolerance,
        damping_init=damping_init,
        damping_min=damping_min,
        damping_max=damping_max,
        damping_up=damping_up,
        damping_down=damping_down,
    )

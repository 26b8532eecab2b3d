"""The two least-squares problems of eq. 15 with analytic, structured derivatives.

Both problems have residuals of two kinds:

* *local* residuals ``r_{k,t}`` that depend only on the step-t quantities ``z_t`` (path: the
  point; motion: state [x, y, psi, v] and control [a, delta]);
* *linear* residuals (differences over time: jerk, steering rate, path smoothness) with
  constant Jacobians.

What the solver needs is :meth:`normal_equations`: the cost, ``g = J^T r`` and ``H = J^T J``,
formed from the structure without ever building the dense Jacobian:

* the local residuals' Jacobian w.r.t. z_t, ``Jl (B, K, n_z, T)``, is tiny; its per-step Gram
  matrices ``M_t = Jl_t^T Jl_t`` and gradients ``Jl_t^T r_t`` are cheap elementwise products;
* for the motion problem ``z_t = G_t u`` to first order, with ``G (B, 6, T, n)`` the rollout
  Jacobian (lower triangular in time) stacked over the control selection. ``M_t`` is block
  diagonal ([x, y, psi] | [v, a, delta]), so ``M_t G_t`` is six broadcast multiply-adds, and
  ``[H_local | g_local] = G^T [M G | gz]`` is one ``(n, 6T) @ (6T, n + 1)`` product; for the path
  problem ``H_local`` is block diagonal (2x2 per step);
* the linear residuals' ``J^T J`` is a constant computed once.

Layout: per-step quantities are ``(B, ..., T)`` with time innermost and x/y as leading rows, so
that reductions and broadcasts run over contiguous rows (small trailing dimensions make every op
several times slower on CPU). For small batches these problems are bound by the per-op cost of
eager PyTorch (a few microseconds), so the motion problem also keeps constant tensors cached
(:func:`_motion_constants`), 0-dim tensors for scalar constants, and scratch buffers for the
Jacobian pieces that are overwritten in place (``normal_equations`` never runs under autograd).

``residuals(x)`` is plain differentiable torch (the fallback test and the implicit backward);
``residuals_and_jacobian(x)`` returns the dense ``(B, N_r, n_x)`` Jacobian, built from the
same pieces (used by the implicit backward and to cross-check the solver against scipy).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Mapping

import numpy as np
import torch

from hpp.refine import bicycle
from hpp.refine.config import WEIGHT_NAMES, RefineConfig
from hpp.refine.context import GridGeometry, RefineContext
from hpp.refine.fields import FieldSources, SourceField, build_field_sources
from hpp.refine.frenet import FrenetFrame


def _difference_matrix(T: int, order: int, dtype, device) -> torch.Tensor:
    """``(T, T)`` matrix of backward differences of ``order`` (1 or 2), the values before
    step 1 being supplied separately as an offset."""
    eye = torch.eye(T, dtype=dtype, device=device)
    first = eye - torch.diag(torch.ones(T - 1, dtype=dtype, device=device), -1)
    return first if order == 1 else first @ first


def _interleaved_kron(D: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``(B, 2, T, 2T)`` Jacobian of two channels ``c`` with ``r_c = scale_c * D @ v_c``, where
    the variables are interleaved ``[v_0(t=1), v_1(t=1), v_0(t=2), ...]``.

    Args:
        D: ``(T, T)``; scale: ``(B, 2)``.
    """
    T = D.shape[0]
    eye2 = torch.eye(2, dtype=D.dtype, device=D.device)
    J = D[None, :, :, None] * eye2[:, None, None, :]  # (2, T, T, 2)
    return (scale[:, :, None, None, None] * J).reshape(scale.shape[0], 2, T, 2 * T)


@functools.lru_cache(maxsize=32)
def _motion_constants(
    T: int, dt: float, wheelbase: float, box: tuple[float, float, float], dtype: torch.dtype, device: torch.device
) -> SimpleNamespace:
    """Constant tensors of :class:`MotionProblem` for a horizon, cached across problems
    (built as normal tensors even under inference_mode; never modified in place)."""
    min_accel, max_accel, max_steer = box
    n = 2 * T
    with torch.inference_mode(False):

        def scalar(value: float) -> torch.Tensor:
            return torch.tensor(value, dtype=dtype, device=device)

        c = SimpleNamespace(dt=scalar(dt), k=scalar(dt / wheelbase), zero=scalar(0.0), one=scalar(1.0))
        c.lower = torch.tensor([min_accel, -max_steer], dtype=dtype, device=device).repeat(T)
        c.upper = torch.tensor([max_accel, max_steer], dtype=dtype, device=device).repeat(T)
        c.tri = torch.ones(T, T, dtype=dtype, device=device).tril()  # [j <= t]
        c.dt_tri = dt * c.tri
        c.cols = torch.arange(T, device=device)
        c.rot_dt = torch.tensor([-dt, dt], dtype=dtype, device=device)[None, :, None]
        # G (6, T, T, 2) template: the control rows are the selection u_t.
        G = torch.zeros(6, T, T, 2, dtype=dtype, device=device)
        idx = torch.arange(T, device=device)
        G[4, idx, idx, 0] = 1.0
        G[5, idx, idx, 1] = 1.0
        c.G = G
        # Jerk / steering-rate Jacobian per unit scale (2, T, n) and its Gram per channel.
        D1 = _difference_matrix(T, 1, dtype, device)
        c.J_lin_unit = _interleaved_kron(D1, torch.ones(1, 2, dtype=dtype, device=device))[0]
        Jc = c.J_lin_unit.reshape(2, T, n)
        c.H_lin_unit = Jc.transpose(1, 2) @ Jc  # (2, n, n)
        # Where the constant entries of the local Jacobian sit: (row, z) of anchor x / y,
        # progress, accel, steer (d/d their own variable) and heading (d/dpsi).
        mask = torch.zeros(11, 6, 1, dtype=dtype, device=device)
        for row, col in ((1, 0), (2, 1), (3, 3), (4, 4), (5, 5), (8, 2)):
            mask[row, col] = 1.0
        c.jac_mask = mask
    return c


def _gram(Jl: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step Gram matrices and gradients of the local residuals.

    Args:
        Jl: ``(B, K, Z, T)`` Jacobian of the K local residuals w.r.t. z_t.
        r: ``(B, K, T)`` residuals.
    Returns:
        ``M (B, Z, Z, T)`` = ``Jl_t^T Jl_t`` and ``gz (B, Z, T)`` = ``Jl_t^T r_t``.
    """
    M = (Jl[:, :, :, None] * Jl[:, :, None]).sum(1)
    gz = (Jl * r[:, :, None]).sum(1)
    return M, gz


class PathProblem:
    """Optimise the plan's xy directly: safety field + anchor to the network plan + smoothness.

    Variables ``x (B, 2T)`` = plan xy flattened. ``anchor (B, T, 2)`` is the network plan,
    ``initial_speed (B,)`` fixes the point before step 1 for the second differences
    (the ego at the origin moving along +x).

    ``H`` is block diagonal (2x2 per step, from the field and the anchor) plus the constant
    smoothness block ``w_smooth^2 D2^T D2`` per channel.
    """

    num_local = 3

    def __init__(
        self,
        anchor: torch.Tensor,
        sources: FieldSources,
        weights: dict[str, torch.Tensor],
        initial_speed: torch.Tensor,
        cfg: RefineConfig,
    ):
        self.anchor = anchor
        self.sources = sources
        self.w = weights
        self.B, self.T = anchor.shape[:2]
        self.cfg = cfg
        B, T = self.B, self.T
        dtype, device = anchor.dtype, anchor.device
        self._src = SourceField(sources)
        # The footprint's circles sit on the network plan's headings (the path problem has no
        # heading variable; the anchor keeps the refined path close to it).
        full = torch.cat((torch.zeros_like(anchor[:, :1]), anchor), 1)
        disp = full[:, 1:] - full[:, :-1]
        psi = torch.atan2(disp[..., 1], disp[..., 0] + 1e-12)
        self._heading = torch.stack((torch.cos(psi), torch.sin(psi)), 1)  # (B, 2, T)
        # Points before step 1: p_0 = origin, p_-1 = one step back at the current speed, so
        # step 1's second difference is p_1 - 2 p_0 + p_-1 = p_1 + (-v0 dt, 0).
        prev = torch.zeros(B, 2, 2, dtype=dtype, device=device)  # (B, [p_-1, p_0], xy)
        prev[:, 0, 0] = -initial_speed * cfg.dt
        self._prev = prev
        self._anchor = anchor.permute(0, 2, 1)  # (B, 2, T)
        # Jacobian rows of the anchor residuals: d(x - ax)/d(x, y) = (1, 0), d(y - ay) = (0, 1).
        self._anchor_rows = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=dtype, device=device)[None, :, None]
        self._w_local = torch.stack((weights["safety"], weights["anchor"], weights["anchor"]), 1)[
            ..., None
        ]  # (B, 3, 1)
        self._w_smooth = weights["smooth"][:, None, None]
        D2 = _difference_matrix(T, 2, dtype, device)
        self._J_lin = _interleaved_kron(D2, weights["smooth"][:, None].expand(B, 2))
        J = self._J_lin.reshape(B, 2 * T, 2 * T)
        self._H_lin = J.transpose(1, 2) @ J  # (B, 2T, 2T)
        self.lower = None
        self.upper = None

    @property
    def num_variables(self) -> int:
        return 2 * self.T

    def initial_variables(self) -> torch.Tensor:
        return self.anchor.detach().reshape(self.B, -1)

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, 3)`` [x, y, heading] of the path (heading from the displacements)."""
        xy = x.reshape(self.B, self.T, 2)
        full = torch.cat((torch.zeros_like(xy[:, :1]), xy), 1)
        disp = full[:, 1:] - full[:, :-1]
        heading = torch.atan2(disp[..., 1], disp[..., 0] + 1e-12)
        return torch.cat((xy, heading[..., None]), -1)

    def _forward(self, x: torch.Tensor):
        xy = x.reshape(self.B, self.T, 2)
        planar = xy.transpose(1, 2)  # (B, 2, T)
        field, cache = self._src.value(planar, self._heading)
        r_local = (torch.cat((field[:, None], planar - self._anchor), 1)) * self._w_local
        r_lin = self._w_smooth * torch.diff(xy, n=2, dim=1, prepend=self._prev)  # (B, T, 2)
        return r_local, r_lin, cache

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        r_local, r_lin, _ = self._forward(x)
        return torch.cat((r_local, r_lin.permute(0, 2, 1)), 1).reshape(self.B, -1)

    def _local_jacobian(self, cache) -> torch.Tensor:
        """``(B, 3, 2, T)`` Jacobian of [safety, anchor x, anchor y] w.r.t. the point."""
        B, T = self.B, self.T
        gf, _ = self._src.gradient(cache)  # (B, 2, T)
        return torch.cat((gf, self._anchor_rows.expand(B, 4, T)), 1).view(B, 3, 2, T) * self._w_local[..., None]

    def normal_equations(self, x: torch.Tensor):
        """``(cost (B,), g (B, 2T), H (B, 2T, 2T))`` for the solver."""
        B, T = self.B, self.T
        r_local, r_lin, cache = self._forward(x)
        cost = 0.5 * ((r_local * r_local).sum((1, 2)) + (r_lin * r_lin).sum((1, 2)))
        M, gz = _gram(self._local_jacobian(cache), r_local)  # (B, 2, 2, T), (B, 2, T)
        H = self._H_lin.clone()
        # The (t, t) 2x2 blocks of H, as a (B, 2, 2, T) view.
        H.view(B, T, 2, T, 2).diagonal(dim1=1, dim2=3).add_(M)
        # Smoothness gradient: J_s^T r_s = w_smooth * D2^T r_s (D2^T: forward differences).
        g_lin = self._w_smooth * torch.diff(r_lin, n=2, dim=1, append=r_lin.new_zeros(B, 2, 2))
        g = (gz.transpose(1, 2) + g_lin).reshape(B, -1)
        return cost, g, H

    def residuals_and_jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            B, T = self.B, self.T
            r_local, r_lin, cache = self._forward(x)
            r = torch.cat((r_local, r_lin.permute(0, 2, 1)), 1).reshape(B, -1)
            Jl = self._local_jacobian(cache)  # (B,3,2,T)
            eye = torch.eye(T, dtype=x.dtype, device=x.device)
            J_local = Jl.permute(0, 1, 3, 2)[:, :, :, None, :] * eye[:, :, None]  # (B,3,T,T,2)
            J = torch.cat((J_local.reshape(B, 3, T, 2 * T), self._J_lin), 1)
        return r, J.reshape(B, 5 * T, 2 * T)


@dataclass
class MotionContext:
    """Everything the motion problem needs besides the controls.

    Attributes:
        initial_state: ``(B, 4)`` [x, y, psi, v] at the current step.
        initial_accel, initial_steer: ``(B,)`` current a and delta (first jerk / steering rate).
        anchor: ``(B, T, 2)`` network plan xy.
        plan_speed: ``(B, T)`` network plan speed (progress target where no limit is known).
        frenet: the route's frame or ``None``.
        stop_s: ``(B,)`` red-light stop line arc length; stop_valid ``(B,)`` bool.
        plan_states: optional ``(B, T, 4)`` :func:`hpp.refine.bicycle.states_from_positions` of
            the anchor (reused for the warm start when given).
    """

    initial_state: torch.Tensor
    initial_accel: torch.Tensor
    initial_steer: torch.Tensor
    anchor: torch.Tensor
    plan_speed: torch.Tensor
    frenet: FrenetFrame | None
    stop_s: torch.Tensor
    stop_valid: torch.Tensor
    plan_states: torch.Tensor | None = None


@dataclass(frozen=True)
class MotionKernelConstants:
    """:class:`MotionProblem`'s constants for the compiled backend (float64 numpy; ``B``
    samples, ``T`` steps, ``K`` sources, ``C`` footprint circles).

    Attributes:
        T, dt, k: horizon, step (s), ``dt / wheelbase``.
        v0, psi0: ``(B,)`` initial speed and heading; xy0 ``(B, 2)``.
        weights: ``(B, 11)`` local residual weights (masks folded in); offset ``(B, 11, T)``.
        u_prev: ``(B, 2)`` current [a, delta]; lin_scale ``(B, 2)`` jerk / steering-rate scale.
        plan_speed: ``(B, T)``; stop_line, stop_on ``(B,)``; has_stop, has_sources: flags.
        progress_to_limit: the progress target is the route's speed limit where known
            (``RefineConfig.progress_target``), else the plan's speed.
        source_xy ``(B, 2, T, K)``, source_weight ``(B, T, K)``, source_neg_gamma
            ``(B, 2, T, K)``, circle_offsets ``(B, C)``: the safety field.
        frenet: :meth:`hpp.refine.frenet.FrenetFrame.kernel_tables` or None.
        jac_const: ``(B, 11, 6)`` constant entries of the local Jacobian.
        lower, upper: ``(B, 2T)`` box limits.
    """

    T: int
    dt: float
    k: float
    v0: np.ndarray
    psi0: np.ndarray
    xy0: np.ndarray
    weights: np.ndarray
    offset: np.ndarray
    u_prev: np.ndarray
    lin_scale: np.ndarray
    plan_speed: np.ndarray
    stop_line: np.ndarray
    stop_on: np.ndarray
    has_stop: bool
    progress_to_limit: bool
    has_sources: bool
    source_xy: np.ndarray
    source_weight: np.ndarray
    source_neg_gamma: np.ndarray
    circle_offsets: np.ndarray
    frenet: object
    jac_const: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


@dataclass
class _MotionForward:
    """Intermediate values of one evaluation of :class:`MotionProblem` kept for the
    derivatives (``(B, T)`` unless noted)."""

    v: torch.Tensor
    tan: torch.Tensor
    vt: torch.Tensor  # v tan(delta)
    heading: torch.Tensor  # (B, 2, T) [cos psi, sin psi]
    run_min: torch.Tensor
    run_arg: torch.Tensor
    field_cache: tuple
    loc: object  # FrenetLocation or None
    over: torch.Tensor
    past: torch.Tensor
    r_local: torch.Tensor  # (B, 11, T)
    r_lin: torch.Tensor  # (B, T, 2)


class MotionProblem:
    """MPC over controls ``u_{1:T} = [a, delta]`` of the kinematic bicycle model (all costs).

    Variables ``x (B, 2T)`` = controls flattened; box limits on a and delta by projection.
    Local residual groups per step: safety, anchor x, anchor y, progress, accel, steer,
    lateral accel, lane centre (d), heading error, speed above limit, stop line; linear
    groups: jerk, steering rate. Rule costs are evaluated on the Frenet projection of the
    rolled-out positions; samples without a route get zero rule residuals.

    Scalar constants of the per-iteration code are 0-dim tensors made once here: a Python
    number as an operand costs a tensor construction per op, about as much as the op.
    """

    num_local = 11
    #: Local state/control vector z_t = [x, y, psi, v, a, delta] per step.
    _Z = 6

    def __init__(self, ctx: MotionContext, sources: FieldSources, weights: dict[str, torch.Tensor], cfg: RefineConfig):
        self.ctx = ctx
        self.sources = sources
        self.w = weights
        self.cfg = cfg
        self.B, self.T = ctx.anchor.shape[:2]
        B, T = self.B, self.T
        dtype, device = ctx.anchor.dtype, ctx.anchor.device
        c = _motion_constants(
            T,
            float(cfg.dt),
            float(cfg.wheelbase),
            (float(cfg.min_accel), float(cfg.max_accel), float(cfg.max_steer)),
            dtype,
            device,
        )
        self.lower = c.lower[None].expand(B, -1)
        self.upper = c.upper[None].expand(B, -1)
        if ctx.frenet is not None:
            self.has_route = ctx.frenet.has_route.to(dtype)
        else:
            self.has_route = torch.zeros(self.B, dtype=dtype, device=device)
        self.stop_on = (ctx.stop_valid.bool() & (self.has_route > 0)).to(dtype)
        w = weights
        # Everything below is constant during the solve. Scalar constants of the per-iteration
        # code are 0-dim tensors: a Python number operand costs a tensor construction per op.
        self._src = SourceField(sources)
        self._dt, self._k, self._zero, self._one = c.dt, c.k, c.zero, c.one
        self._tri, self._dt_tri, self._cols, self._rot_dt = c.tri, c.dt_tri, c.cols, c.rot_dt
        x0, y0, psi0, v0 = ctx.initial_state.unbind(-1)
        self._v0 = v0.clamp_min(0.0)[:, None]
        self._psi0 = psi0[:, None]
        self._xy0 = torch.stack((x0, y0), 1)[..., None]  # (B, 2, 1)
        # Residual r = W * (value - offset) per local group, masks folded into W.
        self._W = torch.stack(
            (
                w["safety"],
                w["anchor"],
                w["anchor"],
                w["progress"],
                w["accel"],
                w["steer"],
                w["lat_accel"] / cfg.wheelbase,
                w["lane"] * self.has_route,
                w["heading"] * self.has_route,
                w["speed_limit"],
                w["stop"] * self.stop_on,
            ),
            1,
        )[..., None]
        self._offset = torch.cat(
            (
                torch.zeros_like(ctx.anchor[:, None, :, 0]),
                ctx.anchor.permute(0, 2, 1),
                ctx.anchor.new_zeros(B, self.num_local - 3, T),
            ),
            1,
        )
        if cfg.accel_reference == "plan":
            # The accel group (index 4) measured from the plan's own acceleration: its speed
            # differences, the first from the current speed, within the control bounds.
            plan_v = torch.cat((v0.clamp_min(0.0)[:, None], ctx.plan_speed), 1)
            plan_accel = (torch.diff(plan_v, dim=1) / cfg.dt).clamp(cfg.min_accel, cfg.max_accel)
            self._offset[:, 4] = plan_accel.detach()
        self._stop_line = (ctx.stop_s - cfg.stop_margin_m)[:, None]
        self._u_prev = torch.stack((ctx.initial_accel, ctx.initial_steer), -1)[:, None]  # (B,1,2)
        self._lin_scale = torch.stack((w["jerk"], w["steer_rate"]), -1)[:, None] / cfg.dt
        scale = self._lin_scale[:, 0]  # (B, 2)
        self._J_lin = scale[:, :, None, None] * c.J_lin_unit  # (B, 2, T, n)
        self._H_lin = (scale.square()[:, :, None, None] * c.H_lin_unit).sum(1)  # (B, n, n)
        # Data-dependent simplifications decided once (one host sync at setup).
        self._has_stop = bool(self.stop_on.any())
        self._progress_to_limit = cfg.progress_target == "speed_limit"
        self._has_sources = sources.num_sources > 0
        # Scratch buffers of the derivatives (normal_equations runs without autograd): the
        # constant entries are written here once, the others are overwritten in place by each
        # evaluation, which saves the copies of assembling them with cat/stack.
        Wd = self._W[..., 0].detach()  # (B, 11)
        self._jw = {k: Wd[:, k, None, None] for k in (0, 7, 10)}  # 2-vector rows
        self._jw.update({k: Wd[:, k, None] for k in (6, 9)})
        self._jw[8] = -Wd[:, 8, None, None]
        self._jw_lat2 = 2.0 * Wd[:, 6, None]
        self._jac_mask = c.jac_mask  # (11, 6, 1)
        self._G_template = c.G
        # The scratch buffers themselves (_Jl, _G, _MG) are made on the first torch evaluation:
        # the compiled solver (hpp.refine.compiled) never needs them.

    @functools.cached_property
    def _Jl(self) -> torch.Tensor:
        """``(B, 11, 6, T)`` local-Jacobian scratch, constant entries (weights) filled in."""
        Wd = self._W[..., 0].detach()
        return (Wd[:, :, None, None] * self._jac_mask).expand(-1, -1, -1, self.T).contiguous()

    @functools.cached_property
    def _G(self) -> torch.Tensor:
        """``(B, 6, T, T, 2)`` = d z_t / d u_{j, c}: the control rows are a constant selection,
        d v / d delta = 0; the rest is rewritten per evaluation (see _rollout_jacobian)."""
        return self._G_template.expand(self.B, -1, -1, -1, -1).contiguous()

    @functools.cached_property
    def _MG(self) -> torch.Tensor:
        """``(B, 6T, n + 1)`` [M_t G_t | J_local^T r] stacked over (z, t): the right factor of
        one matmul for H and g."""
        return self._W.new_empty(self.B, self._Z * self.T, 2 * self.T + 1)

    @property
    def num_variables(self) -> int:
        return 2 * self.T

    def initial_variables(self) -> torch.Tensor:
        """Controls from inverse dynamics of the network plan, projected onto the limits."""
        with torch.no_grad():
            states = self.ctx.plan_states
            if states is None:
                states = bicycle.states_from_positions(self.ctx.anchor, self.ctx.initial_state, self.cfg.dt)
            u = bicycle.inverse_dynamics(states, self.ctx.initial_state, self.cfg.dt, self.cfg.wheelbase)
            u = torch.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0)
            return self.project(u.reshape(self.B, -1))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(x, self.upper), self.lower)

    def states(self, x: torch.Tensor) -> torch.Tensor:
        return bicycle.rollout(self.ctx.initial_state, x.reshape(self.B, self.T, 2), self.cfg.dt, self.cfg.wheelbase)

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, 3)`` [x, y, heading] of the rolled-out controls."""
        return self.states(x)[..., :3]

    # -- residuals ------------------------------------------------------------------------
    def _forward(self, x: torch.Tensor) -> _MotionForward:
        """Rollout (as :func:`hpp.refine.bicycle.rollout`) and all residuals."""
        ctx = self.ctx
        B, T = self.B, self.T
        u = x.reshape(B, T, 2)
        a, delta = u.unbind(-1)
        # v_t = max(0, v_{t-1} + a_t dt) in closed form (see bicycle._reflected_speed).
        free = torch.cumsum(a, 1).mul_(self._dt).add_(self._v0)
        run_min, run_arg = torch.cummin(free, 1)
        v = free - run_min.clamp_max(0.0)
        tan = torch.tan(delta)
        vt = v * tan
        psi = torch.cumsum(vt, 1).mul_(self._k).add_(self._psi0)
        heading = torch.stack((torch.cos(psi), torch.sin(psi)), 1)  # (B, 2, T)
        xy = torch.cumsum(heading * v[:, None], 2).mul_(self._dt).add_(self._xy0)  # (B, 2, T)
        if self._has_sources:
            field, field_cache = self._src.value(xy, heading)
        else:
            field, field_cache = torch.zeros_like(v), None
        frenet = ctx.frenet
        if frenet is not None:
            loc = frenet.locate(xy)
            lateral, limit = loc.d, frenet.speed_limit_at(loc)
            T_ref = frenet.tangent_at(loc)
            # wrap(psi - atan2(T)) = atan2(T x h, T . h) with h = (cos psi, sin psi).
            T_rot = torch.stack((-T_ref[:, 1], T_ref[:, 0]), 1)
            heading_err = torch.atan2((T_rot * heading).sum(1), (T_ref * heading).sum(1))
        else:
            loc = None
            lateral = heading_err = limit = torch.zeros_like(v)
        known = limit > self._zero
        over = torch.where(known, (v - limit).relu(), self._zero)
        if self._has_stop:
            past = (frenet.arc_length(loc) - self._stop_line).relu()
        else:
            past = torch.zeros_like(v)
        target = torch.where(known, limit, ctx.plan_speed) if self._progress_to_limit else ctx.plan_speed
        values = torch.cat(
            (
                field[:, None],
                xy,
                (v - target)[:, None],
                u.transpose(1, 2),
                torch.stack((vt * v, lateral, heading_err, over, past), 1),
            ),
            1,
        )  # (B,11,T)
        r_local = (values - self._offset) * self._W
        r_lin = torch.diff(u, dim=1, prepend=self._u_prev) * self._lin_scale  # (B, T, 2)
        return _MotionForward(v, tan, vt, heading, run_min, run_arg, field_cache, loc, over, past, r_local, r_lin)

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        f = self._forward(x)
        return torch.cat((f.r_local, f.r_lin.permute(0, 2, 1)), 1).reshape(self.B, -1)

    def _v_sec2(self, f: _MotionForward) -> torch.Tensor:
        """``v (1 + tan^2 delta)`` ``(B, T)``, the speed factor of the heading derivatives."""
        return f.v * torch.addcmul(self._one, f.tan, f.tan)

    def _local_jacobian(self, f: _MotionForward, v_sec2: torch.Tensor) -> torch.Tensor:
        """``(B, 11, 6, T)`` Jacobian of the local residuals w.r.t. z_t = [x, y, psi, v, a,
        delta] (weights included), written into the scratch buffer (constant entries were set
        at construction). ``v_sec2 = v (1 + tan^2 delta)``."""
        Jl, w = self._Jl, self._jw
        if self._has_sources:  # safety: d/dxy, d/dpsi
            gxy, gpsi = self._src.gradient(f.field_cache, f.heading)
            torch.mul(gxy, w[0], out=Jl[:, 0, 0:2])
            torch.mul(gpsi, w[0][:, 0], out=Jl[:, 0, 2])
        torch.mul(f.vt, self._jw_lat2, out=Jl[:, 6, 3])  # lateral accel: d/dv
        torch.mul(v_sec2 * f.v, w[6], out=Jl[:, 6, 5])  #   d/ddelta
        torch.mul(f.over > self._zero, w[9], out=Jl[:, 9, 3])  # speed limit: d/dv
        if f.loc is not None:
            ds, dd, dh = self.ctx.frenet.derivatives(f.loc)  # (B,2,T)
            torch.mul(dd, w[7], out=Jl[:, 7, 0:2])  # lane
            torch.mul(dh, w[8], out=Jl[:, 8, 0:2])  # heading (w[8] < 0)
            if self._has_stop:
                torch.mul(ds, w[10] * (f.past > self._zero)[:, None], out=Jl[:, 10, 0:2])
        return Jl

    def _rollout_jacobian(self, f: _MotionForward, v_sec2: torch.Tensor) -> torch.Tensor:
        """``G (B, 6, T, n)``: d z_t / d u in component-major layout (the analytic rollout
        Jacobian of :func:`hpp.refine.bicycle.rollout_jacobian` stacked over the control
        selection), written into the scratch buffer."""
        B, T = self.B, self.T
        G = self._G  # (B, 6, T, T, 2)
        # dv_t/da_j = dt [j <= t], minus dt [j <= argmin_t] while the speed is reflected at 0.
        below = (self._cols <= f.run_arg[..., None]) & (f.run_min < self._zero)[..., None]
        dv_da = torch.where(below, self._zero, self._dt_tri, out=G[:, 3, :, :, 0])
        # psi_t = psi_{t-1} + k v_t tan(delta_t).
        torch.mul(dv_da, (self._k * f.tan)[..., None], out=G[:, 2, :, :, 0]).cumsum_(1)
        torch.mul(self._tri, (self._k * v_sec2)[:, None, :], out=G[:, 2, :, :, 1])
        # p_t = p_{t-1} + dt v_t [cos psi_t, sin psi_t]: increments of d p / d u, summed over t.
        h = f.heading
        normal = h.flip(1) * (self._rot_dt * f.v[:, None])  # dt v (-sin, cos)
        torch.mul((self._dt * h)[..., None, None], G[:, 3:4], out=G[:, 0:2]).addcmul_(
            normal[..., None, None], G[:, 2:3]
        ).cumsum_(2)
        return G.view(B, self._Z, T, 2 * T)

    def normal_equations(self, x: torch.Tensor):
        """``(cost (B,), g (B, 2T), H (B, 2T, 2T))`` for the solver (see module doc)."""
        B, T, n, Z = self.B, self.T, 2 * self.T, self._Z
        f = self._forward(x)
        r, r_lin = f.r_local, f.r_lin
        cost = 0.5 * ((r * r).sum((1, 2)) + (r_lin * r_lin).sum((1, 2)))
        v_sec2 = self._v_sec2(f)
        M, gz = _gram(self._local_jacobian(f, v_sec2), r)  # (B, 6, 6, T), (B, 6, T)
        G = self._rollout_jacobian(f, v_sec2)  # (B, 6, T, n)
        # M_t G_t. M_t is block diagonal ([x, y, psi] | [v, a, delta]: no residual couples the
        # two), so each block row is three broadcast multiply-adds; a batched (T, 6, 6) matmul
        # is an order of magnitude slower on CPU for such small matrices.
        rhs = self._MG  # (B, 6T, n + 1)
        MG = rhs[..., :n].view(B, Z, T, n)
        for rows in (slice(0, 3), slice(3, 6)):
            c0 = rows.start
            out = torch.mul(M[:, rows, c0, :, None], G[:, c0, None], out=MG[:, rows])
            for c in (c0 + 1, c0 + 2):
                out.addcmul_(M[:, rows, c, :, None], G[:, c, None])
        rhs[..., n] = gz.view(B, Z * T)
        Hg = G.view(B, Z * T, n).transpose(1, 2) @ rhs  # (B, n, n + 1)
        # Jerk / steering rate: J_lin^T r_lin = -scale * forward differences of r_lin.
        g_lin = torch.diff(r_lin, dim=1, append=torch.zeros_like(r_lin[:, :1])) * (-self._lin_scale)
        return cost, Hg[..., n] + g_lin.reshape(B, n), Hg[..., :n] + self._H_lin

    def kernel_constants(self) -> "MotionKernelConstants":
        """Everything constant during a solve, as float64 numpy arrays: the interface of the
        compiled backend (:mod:`hpp.refine.compiled`)."""

        def arr(t: torch.Tensor, dtype=np.float64) -> np.ndarray:
            return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=dtype)

        B, T = self.B, self.T
        src = self._src
        K = src.w.shape[-1]
        has_sources = bool(self._has_sources and K > 0)
        if has_sources:
            sxy, sw, neg_gamma = arr(src.sxy), arr(src.w), arr(src.neg_gamma)
        else:
            sxy, sw, neg_gamma = np.zeros((B, 2, T, 1)), np.zeros((B, T, 1)), np.zeros((B, 2, T, 1))
        Wd = arr(self._W[..., 0])
        return MotionKernelConstants(
            T=T,
            dt=float(self.cfg.dt),
            k=float(self.cfg.dt) / float(self.cfg.wheelbase),
            v0=arr(self._v0[:, 0]),
            psi0=arr(self._psi0[:, 0]),
            xy0=arr(self._xy0[..., 0]),
            weights=Wd,
            offset=arr(self._offset),
            u_prev=arr(self._u_prev[:, 0]),
            lin_scale=arr(self._lin_scale[:, 0]),
            plan_speed=arr(self.ctx.plan_speed),
            stop_line=arr(self._stop_line[:, 0]),
            stop_on=arr(self.stop_on),
            has_stop=bool(self._has_stop),
            progress_to_limit=self._progress_to_limit,
            has_sources=has_sources,
            source_xy=sxy,
            source_weight=sw,
            source_neg_gamma=neg_gamma,
            circle_offsets=arr(src.offsets),
            frenet=None if self.ctx.frenet is None else self.ctx.frenet.kernel_tables(),
            jac_const=Wd[:, :, None] * arr(self._jac_mask[..., 0])[None],
            lower=arr(self.lower),
            upper=arr(self.upper),
        )

    def residuals_and_jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            B, T, n = self.B, self.T, 2 * self.T
            f = self._forward(x)
            r = torch.cat((f.r_local, f.r_lin.permute(0, 2, 1)), 1).reshape(B, -1)
            v_sec2 = self._v_sec2(f)
            J_local = torch.einsum(
                "bkct,bctn->bktn", self._local_jacobian(f, v_sec2), self._rollout_jacobian(f, v_sec2)
            )
            J = torch.cat((J_local, self._J_lin), 1).reshape(B, (self.num_local + 2) * T, n)
        return r, J


def problem_weights(
    cfg: RefineConfig,
    overrides: Mapping[str, torch.Tensor | float] | None,
    B: int,
    dtype: torch.dtype,
    device: torch.device,
) -> dict[str, torch.Tensor]:
    """``(B,)`` tensor per weight name: the configured values, replaced by ``overrides``."""
    overrides = dict(overrides or {})
    unknown = set(overrides) - set(WEIGHT_NAMES)
    if unknown:
        raise KeyError(f"unknown weights {sorted(unknown)}; choose from {WEIGHT_NAMES}")
    # The plain numbers in one tensor (one op instead of one per weight).
    numbers = [
        float(overrides.get(name, cfg.weight(name))) if not isinstance(overrides.get(name), torch.Tensor) else 0.0
        for name in WEIGHT_NAMES
    ]
    rows = torch.tensor(numbers, dtype=dtype, device=device)[:, None].expand(-1, B).unbind(0)
    out = dict(zip(WEIGHT_NAMES, rows))
    for name, value in overrides.items():
        if isinstance(value, torch.Tensor):
            w = value.to(dtype=dtype, device=device)
            out[name] = w.expand(B) if w.dim() == 0 else w.reshape(B)
    return out


def initial_state(plan_xy: torch.Tensor, ego_status: torch.Tensor | None, cfg: RefineConfig):
    """``(B, 4)`` state [0, 0, 0, v], ``(B,)`` current acceleration and steering, from
    ``ego_status (B, 5)`` (rows with a non-finite value: the plan's first-step speed)."""
    B = plan_xy.shape[0]
    plan_speed0 = plan_xy[:, 0].norm(dim=-1) / cfg.dt
    if ego_status is None:
        speed, accel, yaw_rate = plan_speed0, torch.zeros_like(plan_speed0), torch.zeros_like(plan_speed0)
    else:
        if ego_status.shape != (B, 5):
            raise ValueError(f"ego_status must be (B, 5), got {tuple(ego_status.shape)}")
        es = ego_status.to(plan_xy.dtype)
        ok = torch.isfinite(es).all(-1)
        speed = torch.where(ok, es[:, 2].clamp_min(0.0), plan_speed0)
        accel = torch.where(ok, es[:, 3], torch.zeros_like(speed))
        yaw_rate = torch.where(ok, es[:, 4], torch.zeros_like(speed))
    moving = speed > 1.0
    steer = torch.where(
        moving, torch.atan(cfg.wheelbase * yaw_rate / speed.clamp_min(1.0)), torch.zeros_like(speed)
    ).clamp(-cfg.max_steer, cfg.max_steer)
    accel = accel.clamp(cfg.min_accel, cfg.max_accel)
    zero = torch.zeros_like(speed)
    return torch.stack((zero, zero, zero, speed), -1), accel, steer


def build_problem(
    plan: torch.Tensor,
    ctx: RefineContext,
    cfg: RefineConfig,
    grid: GridGeometry,
    weights: Mapping[str, torch.Tensor | float] | None = None,
):
    """The least-squares problem :func:`hpp.refine.refine_plan` solves (arguments as there).

    Returns ``(problem, sources, weights)``: a :class:`PathProblem` or :class:`MotionProblem`,
    the :class:`hpp.refine.fields.FieldSources` and the weight tensors by name.
    """
    B, T, C = plan.shape
    dtype, device = plan.dtype, plan.device
    plan_xy = plan[..., :2]
    w = problem_weights(cfg, weights, B, dtype, device)
    state0, accel0, steer0 = initial_state(plan_xy.detach(), ctx.ego_status, cfg)
    plan_states = bicycle.states_from_positions(plan_xy.detach(), state0, cfg.dt)
    # The footprint of the input plan places the sources' masks: its heading column when
    # given, else the heading of its displacements.
    heading = plan[..., 2].detach() if C == 3 else plan_states[..., 2]
    sources = build_field_sources(plan_xy.detach(), heading, ctx, cfg, grid)
    if cfg.problem == "path":
        return PathProblem(plan_xy, sources, w, state0[:, 3], cfg), sources, w
    frenet = None
    route, route_valid = ctx.route, ctx.route_valid
    if route is not None and route.shape[1] > 0:
        if route_valid is None:
            route_valid = torch.ones(route.shape[:2], dtype=torch.bool, device=device)
        frenet = FrenetFrame(
            route.to(dtype), route_valid, None if ctx.route_speed_limit is None else ctx.route_speed_limit.to(dtype)
        )
    if ctx.route_stop_s is None or ctx.route_stop_valid is None:
        stop_s = torch.zeros(B, dtype=dtype, device=device)
        stop_valid = torch.zeros(B, dtype=torch.bool, device=device)
    else:
        stop_valid = ctx.route_stop_valid.bool() & torch.isfinite(ctx.route_stop_s)
        stop_s = torch.where(stop_valid, ctx.route_stop_s.to(dtype), torch.zeros_like(stop_valid, dtype=dtype))
    motion_ctx = MotionContext(
        state0, accel0, steer0, plan_xy, plan_states[..., 3], frenet, stop_s, stop_valid, plan_states
    )
    return MotionProblem(motion_ctx, sources, w, cfg), sources, w

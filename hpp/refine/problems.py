"""The two least-squares problems of eq. 15 with analytic, structured Jacobians.

Both problems have residuals of two kinds:

* *local* residuals ``r_{k,t}`` that depend only on the step-t quantities ``z_t`` (path: the
  point; motion: state [x, y, psi, v] and control [a, delta]). Their Jacobian is ``(B, K, T,
  n_z)``; for the motion problem it is chained with the analytic rollout Jacobian
  ``d state / d controls``.
* *linear* residuals (differences over time: jerk, steering rate, path smoothness) with
  constant Jacobians.

``residuals(x)`` is plain differentiable torch (used for the cost, the fallback test and the
implicit backward); ``residuals_and_jacobian(x)`` adds the Jacobian ``(B, N_r, n_x)`` with no
autograd at all, which keeps a Gauss-Newton iteration at a few dozen tensor ops.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from hpp.refine import bicycle
from hpp.refine.config import RefineConfig
from hpp.refine.fields import FieldSources, field_value_and_grad
from hpp.refine.frenet import FrenetFrame


def _difference_matrix(T: int, order: int, dtype, device) -> torch.Tensor:
    """``(T, T)`` matrix of backward differences of ``order`` (1 or 2), the values before
    step 1 being supplied separately as an offset."""
    eye = torch.eye(T, dtype=dtype, device=device)
    first = eye - torch.diag(torch.ones(T - 1, dtype=dtype, device=device), -1)
    return first if order == 1 else first @ first


class PathProblem:
    """Optimise the plan's xy directly: safety field + anchor to the network plan + smoothness.

    Variables ``x (B, 2T)`` = plan xy flattened. ``anchor (B, T, 2)`` is the network plan,
    ``initial_speed (B,)`` fixes the point before step 1 for the second differences
    (the ego at the origin moving along +x).
    """
    num_local = 3

    def __init__(self, anchor: torch.Tensor, sources: FieldSources, weights: dict[str, torch.Tensor],
                 initial_speed: torch.Tensor, cfg: RefineConfig):
        self.anchor = anchor
        self.sources = sources
        self.w = weights
        self.B, self.T = anchor.shape[:2]
        self.cfg = cfg
        dtype, device = anchor.dtype, anchor.device
        self.D2 = _difference_matrix(self.T, 2, dtype, device)
        # Points before step 1: p_0 = origin, p_-1 = one step back at the current speed, so
        # step 1's second difference is p_1 - 2 p_0 + p_-1 = p_1 + (-v0 dt, 0).
        before = torch.zeros(self.B, self.T, 2, dtype=dtype, device=device)
        before[:, 0, 0] = -initial_speed * cfg.dt
        self.smooth_offset = before                     # added to D2 @ plan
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

    def _linear(self, xy: torch.Tensor) -> torch.Tensor:
        return self.w["smooth"][:, None, None] * (torch.einsum("ts,bsc->btc", self.D2, xy)
                                                  + self.smooth_offset)

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        xy = x.reshape(self.B, self.T, 2)
        field, _ = field_value_and_grad(xy, self.sources)
        w = self.w
        local = torch.stack((w["safety"][:, None] * field,
                             w["anchor"][:, None] * (xy[..., 0] - self.anchor[..., 0]),
                             w["anchor"][:, None] * (xy[..., 1] - self.anchor[..., 1])), 1)
        lin = self._linear(xy).permute(0, 2, 1)                              # (B, 2, T)
        return torch.cat((local, lin), 1).reshape(self.B, -1)

    def residuals_and_jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            B, T = self.B, self.T
            xy = x.reshape(B, T, 2)
            field, grad = field_value_and_grad(xy, self.sources)
            w = self.w
            ws, wa, wm = w["safety"][:, None], w["anchor"][:, None], w["smooth"][:, None, None]
            local = torch.stack((ws * field, wa * (xy[..., 0] - self.anchor[..., 0]),
                                 wa * (xy[..., 1] - self.anchor[..., 1])), 1)
            lin = self._linear(xy).permute(0, 2, 1)
            r = torch.cat((local, lin), 1).reshape(B, -1)
            Jl = torch.zeros(B, 3, T, 2, dtype=x.dtype, device=x.device)
            Jl[:, 0] = ws[..., None] * grad
            Jl[:, 1, :, 0] = wa
            Jl[:, 2, :, 1] = wa
            eye = torch.eye(T, dtype=x.dtype, device=x.device)
            J_local = Jl[:, :, :, None, :] * eye[None, None, :, :, None]       # (B, 3, T, T, 2)
            J_lin = torch.zeros(B, 2, T, T, 2, dtype=x.dtype, device=x.device)
            J_lin[:, 0, :, :, 0] = wm[:, :, :] * self.D2
            J_lin[:, 1, :, :, 1] = wm[:, :, :] * self.D2
            J = torch.cat((J_local, J_lin), 1).reshape(B, 5 * T, 2 * T)
        return r, J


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
    """
    initial_state: torch.Tensor
    initial_accel: torch.Tensor
    initial_steer: torch.Tensor
    anchor: torch.Tensor
    plan_speed: torch.Tensor
    frenet: FrenetFrame | None
    stop_s: torch.Tensor
    stop_valid: torch.Tensor


class MotionProblem:
    """MPC over controls ``u_{1:T} = [a, delta]`` of the kinematic bicycle model (all costs).

    Variables ``x (B, 2T)`` = controls flattened; box limits on a and delta by projection.
    Local residual groups per step: safety, anchor x, anchor y, progress, accel, steer,
    lateral accel, lane centre (d), heading error, speed above limit, stop line; linear
    groups: jerk, steering rate. Rule costs are evaluated on the Frenet projection of the
    rolled-out positions; samples without a route get zero rule residuals.
    """
    num_local = 11

    def __init__(self, ctx: MotionContext, sources: FieldSources,
                 weights: dict[str, torch.Tensor], cfg: RefineConfig):
        self.ctx = ctx
        self.sources = sources
        self.w = weights
        self.cfg = cfg
        self.B, self.T = ctx.anchor.shape[:2]
        dtype, device = ctx.anchor.dtype, ctx.anchor.device
        self.D1 = _difference_matrix(self.T, 1, dtype, device)
        lo = torch.tensor([cfg.min_accel, -cfg.max_steer], dtype=dtype, device=device)
        hi = torch.tensor([cfg.max_accel, cfg.max_steer], dtype=dtype, device=device)
        self.lower = lo.repeat(self.T)[None].expand(self.B, -1)
        self.upper = hi.repeat(self.T)[None].expand(self.B, -1)
        if ctx.frenet is not None:
            self.has_route = ctx.frenet.has_route.to(dtype)
        else:
            self.has_route = torch.zeros(self.B, dtype=dtype, device=device)
        self.stop_on = (ctx.stop_valid.bool() & (self.has_route > 0)).to(dtype)

    @property
    def num_variables(self) -> int:
        return 2 * self.T

    def initial_variables(self) -> torch.Tensor:
        """Controls from inverse dynamics of the network plan, projected onto the limits."""
        with torch.no_grad():
            states = bicycle.states_from_positions(self.ctx.anchor, self.ctx.initial_state,
                                                   self.cfg.dt)
            u = bicycle.inverse_dynamics(states, self.ctx.initial_state, self.cfg.dt,
                                         self.cfg.wheelbase)
            u = torch.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0)
            return self.project(u.reshape(self.B, -1))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(x, self.upper), self.lower)

    def states(self, x: torch.Tensor) -> torch.Tensor:
        return bicycle.rollout(self.ctx.initial_state, x.reshape(self.B, self.T, 2), self.cfg.dt,
                               self.cfg.wheelbase)

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, T, 3)`` [x, y, heading] of the rolled-out controls."""
        return self.states(x)[..., :3]

    # -- residuals ------------------------------------------------------------------------
    def _terms(self, u: torch.Tensor, S: torch.Tensor, with_jacobian: bool):
        """Local residuals ``(B, 11, T)`` and, optionally, their Jacobian ``(B, 11, T, 6)``
        w.r.t. z_t = [x, y, psi, v, a, delta]."""
        cfg, ctx, w = self.cfg, self.ctx, self.w
        B, T = self.B, self.T
        xy, psi, v = S[..., :2], S[..., 2], S[..., 3]
        a, delta = u[..., 0], u[..., 1]
        field, field_grad = field_value_and_grad(xy, self.sources)
        if ctx.frenet is not None:
            proj = ctx.frenet.project(xy)
            d, s, ref_heading, limit = proj.d, proj.s, proj.heading, proj.speed_limit
        else:
            zero = torch.zeros_like(v)
            d = s = ref_heading = limit = zero
            proj = None
        known = (limit > 0).to(v.dtype)
        target = torch.where(limit > 0, limit, ctx.plan_speed)
        tan_d = torch.tan(delta)
        L = cfg.wheelbase
        route = self.has_route[:, None]
        heading_err = bicycle.wrap_angle(psi - ref_heading)
        over = v - limit
        past = s - (ctx.stop_s[:, None] - cfg.stop_margin_m)
        W = {k: val[:, None] for k, val in w.items()}
        r = torch.stack((
            W["safety"] * field,
            W["anchor"] * (xy[..., 0] - ctx.anchor[..., 0]),
            W["anchor"] * (xy[..., 1] - ctx.anchor[..., 1]),
            W["progress"] * (v - target),
            W["accel"] * a,
            W["steer"] * delta,
            W["lat_accel"] * v * v * tan_d / L,
            W["lane"] * route * d,
            W["heading"] * route * heading_err,
            W["speed_limit"] * known * torch.relu(over),
            W["stop"] * self.stop_on[:, None] * torch.relu(past),
        ), 1)
        if not with_jacobian:
            return r, None
        Jl = torch.zeros(B, self.num_local, T, 6, dtype=u.dtype, device=u.device)
        Jl[:, 0, :, 0:2] = W["safety"][..., None] * field_grad
        Jl[:, 1, :, 0] = W["anchor"]
        Jl[:, 2, :, 1] = W["anchor"]
        Jl[:, 3, :, 3] = W["progress"]
        Jl[:, 4, :, 4] = W["accel"]
        Jl[:, 5, :, 5] = W["steer"]
        Jl[:, 6, :, 3] = W["lat_accel"] * 2 * v * tan_d / L
        Jl[:, 6, :, 5] = W["lat_accel"] * v * v * (1 + tan_d * tan_d) / L
        if proj is not None:
            Jl[:, 7, :, 0:2] = (W["lane"] * route)[..., None] * proj.dd_dxy
            Jl[:, 8, :, 0:2] = -(W["heading"] * route)[..., None] * proj.dheading_dxy
            Jl[:, 10, :, 0:2] = (W["stop"] * self.stop_on[:, None] * (past > 0))[..., None] \
                * proj.ds_dxy
        Jl[:, 8, :, 2] = W["heading"] * route
        Jl[:, 9, :, 3] = W["speed_limit"] * known * (over > 0)
        return r, Jl

    def _linear(self, u: torch.Tensor) -> torch.Tensor:
        """Jerk and steering-rate residuals ``(B, 2, T)``."""
        ctx, dt = self.ctx, self.cfg.dt
        du = torch.einsum("ts,bsc->bct", self.D1, u)
        du[:, 0, 0] -= ctx.initial_accel
        du[:, 1, 0] -= ctx.initial_steer
        scale = torch.stack((self.w["jerk"], self.w["steer_rate"]), 1)[..., None] / dt
        return scale * du

    def residuals(self, x: torch.Tensor) -> torch.Tensor:
        u = x.reshape(self.B, self.T, 2)
        S = bicycle.rollout(self.ctx.initial_state, u, self.cfg.dt, self.cfg.wheelbase)
        r, _ = self._terms(u, S, with_jacobian=False)
        return torch.cat((r, self._linear(u)), 1).reshape(self.B, -1)

    def residuals_and_jacobian(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            B, T, cfg = self.B, self.T, self.cfg
            u = x.reshape(B, T, 2)
            S = bicycle.rollout(self.ctx.initial_state, u, cfg.dt, cfg.wheelbase)
            r_local, Jl = self._terms(u, S, with_jacobian=True)
            r = torch.cat((r_local, self._linear(u)), 1).reshape(B, -1)
            dS = bicycle.rollout_jacobian(self.ctx.initial_state, u, S, cfg.dt, cfg.wheelbase)
            J_local = torch.einsum("bktc,btcjn->bktjn", Jl[..., :4], dS)
            t_idx = torch.arange(T, device=x.device)
            J_local[:, :, t_idx, t_idx, :] += Jl[..., 4:]
            scale = torch.stack((self.w["jerk"], self.w["steer_rate"]), 1) / cfg.dt  # (B, 2)
            J_lin = torch.zeros(B, 2, T, T, 2, dtype=x.dtype, device=x.device)
            J_lin[:, 0, :, :, 0] = scale[:, 0, None, None] * self.D1
            J_lin[:, 1, :, :, 1] = scale[:, 1, None, None] * self.D1
            J = torch.cat((J_local, J_lin), 1).reshape(B, (self.num_local + 2) * T, 2 * T)
        return r, J

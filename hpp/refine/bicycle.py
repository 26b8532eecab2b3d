"""Kinematic bicycle model: forward dynamics, inverse dynamics and the rollout Jacobian.

State ``[x, y, psi, v]`` (ego frame, radians, m/s), control ``u = [a, delta]`` (m/s^2, rad).
Semi-implicit Euler as in DIPP (the control of step t acts on step t directly, so inverse
dynamics from positions is well defined):

    v_t   = max(0, v_{t-1} + a_t dt)
    psi_t = psi_{t-1} + v_t tan(delta_t) / L * dt
    p_t   = p_{t-1} + v_t [cos psi_t, sin psi_t] dt

Every step is a cumulative sum, so the rollout has no Python loop over time; the ``v >= 0``
clamp of the recursion is computed in closed form (Lindley/Skorokhod reflection:
``v_t = S_t - min(0, min_{k<=t} S_k)`` with ``S_t = v_0 + dt * sum_{j<=t} a_j``).

Shapes: ``B`` batch, ``T`` steps; states ``(B, T, 4)`` are steps 1..T, controls ``(B, T, 2)``
are u_1..u_T, the initial state ``(B, 4)`` is step 0.
"""

from __future__ import annotations

import torch

from hpp.data.geometry import wrap_angle


def clamp_controls(controls: torch.Tensor, min_accel: float, max_accel: float, max_steer: float) -> torch.Tensor:
    """Project ``controls (B, T, 2)`` onto the box limits."""
    a = controls[..., 0].clamp(min_accel, max_accel)
    delta = controls[..., 1].clamp(-max_steer, max_steer)
    return torch.stack((a, delta), -1)


def _reflected_speed(initial_speed: torch.Tensor, accel: torch.Tensor, dt: float):
    """Speeds ``(B, T)`` of ``v_t = max(0, v_{t-1} + a_t dt)`` and the reflection bookkeeping."""
    free = initial_speed[:, None] + dt * torch.cumsum(accel, dim=1)
    run_min, run_argmin = torch.cummin(free, dim=1)
    reflect = run_min < 0
    speed = free - torch.where(reflect, run_min, torch.zeros_like(run_min))
    return speed, reflect, run_argmin


def rollout(initial_state: torch.Tensor, controls: torch.Tensor, dt: float, wheelbase: float) -> torch.Tensor:
    """Forward dynamics ``tau_{t+1} = T(tau_t, u_t)`` for all steps.

    Args:
        initial_state: ``(B, 4)`` [x, y, psi, v] at step 0 (v < 0 is treated as 0).
        controls: ``(B, T, 2)`` [a, delta] (not clamped here; see :func:`clamp_controls`).
    Returns:
        ``(B, T, 4)`` states at steps 1..T.
    """
    x0, y0, psi0, v0 = initial_state.unbind(-1)
    speed, _, _ = _reflected_speed(v0.clamp_min(0.0), controls[..., 0], dt)
    psi = psi0[:, None] + (dt / wheelbase) * torch.cumsum(speed * torch.tan(controls[..., 1]), 1)
    x = x0[:, None] + dt * torch.cumsum(speed * torch.cos(psi), 1)
    y = y0[:, None] + dt * torch.cumsum(speed * torch.sin(psi), 1)
    return torch.stack((x, y, psi, speed), -1)


def rollout_jacobian(
    initial_state: torch.Tensor, controls: torch.Tensor, states: torch.Tensor, dt: float, wheelbase: float
) -> torch.Tensor:
    """Analytic ``d states / d controls``: ``(B, T, 4, T, 2)`` (state t, component, control j,
    channel); lower triangular in (t, j). ``states`` must be ``rollout(initial_state, controls)``.
    """
    B, T = controls.shape[:2]
    dtype, device = controls.dtype, controls.device
    _, _, _, v0 = initial_state.unbind(-1)
    _, reflect, run_argmin = _reflected_speed(v0.clamp_min(0.0), controls[..., 0], dt)
    tri = torch.ones(T, T, dtype=dtype, device=device).tril()  # [j <= t]
    cols = torch.arange(T, device=device)
    # dv_t/da_j = dt [j <= t] - dt [j <= argmin_t] [reflecting]
    below_min = (cols[None, None, :] <= run_argmin[..., None]) & reflect[..., None]
    dv_da = dt * (tri[None] - below_min.to(dtype))  # (B, T, T)
    psi, speed = states[..., 2], states[..., 3]
    tan_d = torch.tan(controls[..., 1])
    sec2 = 1.0 + tan_d * tan_d
    k = dt / wheelbase
    dpsi_da = k * torch.cumsum(tan_d[..., None] * dv_da, dim=1)
    dpsi_dd = k * tri[None] * (speed * sec2)[:, None, :]
    cos_p, sin_p = torch.cos(psi)[..., None], torch.sin(psi)[..., None]
    v_ = speed[..., None]
    dx_da = dt * torch.cumsum(cos_p * dv_da - v_ * sin_p * dpsi_da, 1)
    dy_da = dt * torch.cumsum(sin_p * dv_da + v_ * cos_p * dpsi_da, 1)
    dx_dd = dt * torch.cumsum(-v_ * sin_p * dpsi_dd, 1)
    dy_dd = dt * torch.cumsum(v_ * cos_p * dpsi_dd, 1)
    zero = torch.zeros_like(dv_da)
    d_da = torch.stack((dx_da, dy_da, dpsi_da, dv_da), 2)  # (B, T, 4, T)
    d_dd = torch.stack((dx_dd, dy_dd, dpsi_dd, zero), 2)
    return torch.stack((d_da, d_dd), -1)  # (B, T, 4, T, 2)


def inverse_dynamics(
    states: torch.Tensor, initial_state: torch.Tensor, dt: float, wheelbase: float, min_speed: float = 1e-3
) -> torch.Tensor:
    """Inverse dynamics ``u_t = T^-1(tau_{t+1}, tau_t)`` for all steps.

    Args:
        states: ``(B, T, 4)`` [x, y, psi, v] at steps 1..T.
        initial_state: ``(B, 4)`` at step 0.
        min_speed: below this speed the steering is undetermined and set to 0.
    Returns:
        ``(B, T, 2)`` [a, delta] (not clamped).
    """
    full = torch.cat((initial_state[:, None], states), 1)
    accel = (full[:, 1:, 3] - full[:, :-1, 3]) / dt
    dpsi = wrap_angle(full[:, 1:, 2] - full[:, :-1, 2])
    speed = full[:, 1:, 3]
    moving = speed.abs() > min_speed
    safe_speed = torch.where(moving, speed, torch.ones_like(speed))
    delta = torch.where(moving, torch.atan(wheelbase * dpsi / (safe_speed * dt)), torch.zeros_like(dpsi))
    return torch.stack((accel, delta), -1)


def states_from_positions(
    plan_xy: torch.Tensor, initial_state: torch.Tensor, dt: float, min_step: float = 1e-3
) -> torch.Tensor:
    """States ``(B, T, 4)`` consistent with the model that pass through ``plan_xy (B, T, 2)``.

    Speed is the displacement per step over dt and the heading the displacement's direction
    (kept from the previous step while standing still), so ``rollout(inverse_dynamics(...))``
    reproduces the positions whenever no limit is hit. Not differentiable through the
    standstill fallback; used to warm-start the controls.
    """
    full = torch.cat((initial_state[:, None, :2], plan_xy), 1)
    disp = full[:, 1:] - full[:, :-1]  # (B, T, 2)
    step = disp.norm(dim=-1)
    moving = step > min_step
    psi_raw = torch.atan2(disp[..., 1], disp[..., 0])
    T = plan_xy.shape[1]
    # Forward-fill the last moving step's heading (index -1 = the initial heading).
    idx = torch.where(moving, torch.arange(T, device=plan_xy.device), -1)
    idx = torch.cummax(idx, dim=1).values
    psi_cat = torch.cat((initial_state[:, None, 2], psi_raw), 1)
    psi = torch.gather(psi_cat, 1, idx + 1)
    # Unwrap so that consecutive headings differ by less than pi.
    dpsi = wrap_angle(torch.diff(torch.cat((initial_state[:, None, 2], psi), 1), dim=1))
    psi = initial_state[:, None, 2] + torch.cumsum(dpsi, 1)
    return torch.stack((plan_xy[..., 0], plan_xy[..., 1], psi, step / dt), -1)

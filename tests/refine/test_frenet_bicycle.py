"""Frenet frame and kinematic bicycle model: round trips and analytic derivatives."""

from __future__ import annotations

import math

import pytest
import torch

from hpp.refine import bicycle
from hpp.refine.frenet import FrenetFrame


def curved_route(B: int = 2, R: int = 90, radius: float = 30.0, dtype=torch.float64):
    """Straight for 20 m, then an arc of ``radius`` (left for sample 0, right for 1), 1 m apart."""
    s = torch.arange(R, dtype=dtype)
    pts = []
    for b in range(B):
        sign = 1.0 if b % 2 == 0 else -1.0
        x = torch.where(s < 20, s, 20 + radius * torch.sin((s - 20) / radius))
        y = torch.where(s < 20, torch.zeros_like(s), sign * radius * (1 - torch.cos((s - 20) / radius)))
        pts.append(torch.stack((x - 5.0, y), -1))
    xy = torch.stack(pts)
    route = torch.zeros(B, R, 5, dtype=dtype)
    route[..., :2] = xy
    route[..., 4] = s - 5.0
    return route, torch.ones(B, R, dtype=torch.bool)


def test_frenet_round_trips_curved_route():
    route, valid = curved_route()
    frame = FrenetFrame(route, valid)
    g = torch.Generator().manual_seed(0)
    sd = torch.stack(
        (
            torch.rand(2, 200, generator=g, dtype=torch.float64) * 75 - 3,
            torch.rand(2, 200, generator=g, dtype=torch.float64) * 8 - 4,
        ),
        -1,
    )
    xy = frame.to_cartesian(sd)
    back = frame.to_frenet(xy)
    assert torch.allclose(back, sd, atol=1e-9), (back - sd).abs().max()
    again = frame.to_cartesian(back)
    assert torch.allclose(again, xy, atol=1e-9)
    # Cartesian first: points scattered around the route.
    pts = xy + 0.3 * torch.randn(xy.shape, generator=g, dtype=torch.float64)
    assert torch.allclose(frame.to_cartesian(frame.to_frenet(pts)), pts, atol=1e-9)


def test_frenet_straight_route_is_shifted_xy_and_float32_ok():
    R = 50
    route = torch.zeros(1, R, 5)
    route[0, :, 0] = torch.arange(R) - 10.0
    route[0, :, 4] = torch.arange(R) - 10.0
    frame = FrenetFrame(route, torch.ones(1, R, dtype=torch.bool))
    xy = torch.tensor([[[0.0, 0.0], [5.0, 1.5], [20.0, -2.0], [-15.0, 0.5], [45.0, 1.0]]])
    sd = frame.to_frenet(xy)
    # s is the route's own s (route s = x here), extrapolated past both ends; d = y.
    assert torch.allclose(sd, xy, atol=1e-5)
    proj = frame.project(xy)
    assert torch.allclose(proj.heading, torch.zeros(1, 5), atol=1e-6)


def test_frenet_derivatives_match_autograd():
    route, valid = curved_route()
    frame = FrenetFrame(route, valid)
    g = torch.Generator().manual_seed(1)
    sd = torch.stack(
        (
            torch.rand(2, 40, generator=g, dtype=torch.float64) * 60 + 2,
            torch.rand(2, 40, generator=g, dtype=torch.float64) * 6 - 3,
        ),
        -1,
    )
    xy = frame.to_cartesian(sd).requires_grad_(True)
    proj = frame.project(xy)
    for value, analytic in ((proj.s, proj.ds_dxy), (proj.d, proj.dd_dxy), (proj.heading, proj.dheading_dxy)):
        auto = torch.autograd.grad(value.sum(), xy, retain_graph=True)[0]
        assert torch.allclose(auto, analytic, atol=1e-8), (auto - analytic).abs().max()


@pytest.mark.parametrize("R", [0, 1, 5])
def test_frenet_degenerate_routes_give_zeros(R):
    route = torch.zeros(2, R, 5)
    valid = torch.zeros(2, R, dtype=torch.bool)
    if R == 5:
        valid[1, 2] = True  # a single valid point is no route either
    frame = FrenetFrame(route, valid)
    assert not frame.has_route.any()
    proj = frame.project(torch.randn(2, 7, 2))
    for v in (proj.s, proj.d, proj.heading, proj.ds_dxy, proj.dd_dxy):
        assert torch.isfinite(v).all() and (v == 0).all()


def random_controls(B, T, g, dtype=torch.float64):
    a = (torch.rand(B, T, generator=g, dtype=dtype) - 0.5) * 4.0
    delta = (torch.rand(B, T, generator=g, dtype=dtype) - 0.5) * 0.6
    return torch.stack((a, delta), -1)


def test_bicycle_inverse_of_forward_is_identity():
    g = torch.Generator().manual_seed(2)
    B, T, dt, L = 4, 50, 0.1, 2.8
    u = random_controls(B, T, g)
    x0 = torch.tensor([[0.0, 0.0, 0.1, 8.0]], dtype=torch.float64).repeat(B, 1)
    states = bicycle.rollout(x0, u, dt, L)
    assert (states[..., 3] > 0).all()  # no clamp active in this test
    u_back = bicycle.inverse_dynamics(states, x0, dt, L)
    assert (u_back - u).abs().max() < 1e-5
    # Forward of the controls recovered from positions only reproduces the positions.
    st = bicycle.states_from_positions(states[..., :2], x0, dt)
    u_pos = bicycle.inverse_dynamics(st, x0, dt, L)
    again = bicycle.rollout(x0, u_pos, dt, L)
    assert (again[..., :2] - states[..., :2]).abs().max() < 1e-5
    assert (u_pos - u).abs().max() < 1e-5


def test_bicycle_speed_never_negative_and_jacobian_matches_autograd():
    g = torch.Generator().manual_seed(3)
    B, T, dt, L = 2, 20, 0.1, 2.8
    u = random_controls(B, T, g)
    u[0, 3:9, 0] = -6.0  # brake to a standstill, then accelerate
    x0 = torch.tensor([[0.0, 0.0, 0.0, 2.0], [1.0, -1.0, 0.3, 5.0]], dtype=torch.float64)
    states = bicycle.rollout(x0, u, dt, L)
    assert (states[..., 3] >= 0).all()
    assert (states[0, :, 3] == 0).any()  # the reflection really happened
    v = x0[0, 3]
    for t in range(T):  # reference: the plain recursion
        v = torch.clamp(v + u[0, t, 0] * dt, min=0.0)
        assert abs(float(v - states[0, t, 3])) < 1e-12
    analytic = bicycle.rollout_jacobian(x0, u, states, dt, L)
    auto = torch.autograd.functional.jacobian(lambda uu: bicycle.rollout(x0, uu, dt, L), u)
    auto = torch.stack([auto[b, :, :, b] for b in range(B)])  # (B, T, 4, T, 2)
    assert torch.allclose(analytic, auto, atol=1e-10), (analytic - auto).abs().max()


def test_wrap_angle():
    a = torch.tensor([0.0, math.pi + 0.1, -math.pi - 0.1, 7.0])
    w = bicycle.wrap_angle(a)
    assert (w <= math.pi).all() and (w > -math.pi).all()
    assert torch.allclose(torch.cos(w), torch.cos(a), atol=1e-6)


def test_frenet_route_with_a_gap_and_invalid_tail():
    """Invalid points inside the route (a gap) and after it: points near valid segments still
    round-trip, and everything stays finite."""
    route, valid = curved_route(B=2, R=90, radius=40.0)
    valid[0, 45] = False  # a gap: segments 44 and 45 are invalid
    valid[1, 70:] = False  # padding after the end
    frame = FrenetFrame(route, valid)
    assert not frame._gapless
    g = torch.Generator().manual_seed(4)
    s = torch.cat(
        (
            torch.rand(2, 60, generator=g, dtype=torch.float64) * 35 + 2,
            torch.rand(2, 60, generator=g, dtype=torch.float64) * 20 + 44,
        ),
        1,
    )
    sd = torch.stack((s, torch.rand(2, 120, generator=g, dtype=torch.float64) * 4 - 2), -1)
    xy = frame.to_cartesian(sd)
    back = frame.to_frenet(xy)
    assert torch.isfinite(back).all()
    near_gap = (sd[..., 0] > 36.0) & (sd[..., 0] < 43.0)  # around sample 0's gap
    ok = torch.ones_like(near_gap)
    ok[0] = ~near_gap[0]
    ok[1] = sd[1, :, 0] < 60.0  # sample 1 ends at s = 64
    assert torch.allclose(back[ok], sd[ok], atol=1e-9), (back[ok] - sd[ok]).abs().max()
    proj = frame.project(xy)
    assert frame.seg_valid.gather(1, proj.segment).all()  # never an invalid segment
    for v in (proj.ds_dxy, proj.dd_dxy, proj.dheading_dxy):
        assert torch.isfinite(v).all()

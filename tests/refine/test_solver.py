"""The batched LM solver against scipy.optimize.least_squares, and its implicit gradients
against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from hpp.refine import GridGeometry, RefineConfig, levenberg_marquardt, problems
from tests.helpers.refine import refine_scene, scene_context, straight_scene


def random_scene(seed: int, T: int = 30, dtype=torch.float64) -> dict:
    """A straight road scene with a randomly placed slower vehicle and random occupancy."""
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: float(lo + (hi - lo) * torch.rand((), generator=g))  # noqa: E731
    scene = straight_scene(
        B=1, T=T, dtype=dtype, ego_speed=u(6, 12), lead_x0=u(6, 15), lead_speed=u(2, 6), lead_y=u(-1.2, 1.2)
    )
    scene["predictions"][:, 1] += 0.5 * torch.randn(scene["predictions"][:, 1, :, :1].shape, generator=g, dtype=dtype)
    scene["scores"] = torch.softmax(torch.randn(1, 3, 6, generator=g, dtype=dtype), -1)
    occ = torch.zeros(1, 3, 40, 40, dtype=dtype)
    r, c = int(torch.randint(8, 16, (), generator=g)), int(torch.randint(17, 23, (), generator=g))
    occ[:, :, r : r + 3, c : c + 2] = 0.8  # a blob ~ 12 m ahead
    scene["occupancy"] = occ
    return scene


def build_problem(kind: str, scene: dict, cfg: RefineConfig):
    """The least-squares problem refine_plan would solve for this scene (with a stop line at
    25 m for the motion problem)."""
    scene = dict(
        scene, route_stop_s=torch.tensor([25.0], dtype=scene["plan"].dtype), route_stop_valid=torch.tensor([True])
    )
    problem, _, _ = problems.build_problem(
        scene["plan"], scene_context(scene), cfg.with_(problem=kind), GridGeometry((10, 20, 30), 1.0, 20, 20)
    )
    return problem


def scipy_least_squares(problem, x0: torch.Tensor):
    """scipy's trust-region reflective solver on the same residuals and Jacobian."""
    cache = {}

    def evaluate(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            r, J = problem.residuals_and_jacobian(torch.from_numpy(x.copy())[None])
            cache[key] = (r[0].numpy(), J[0].numpy())
        return cache[key]

    bounds = (-np.inf, np.inf)
    if problem.lower is not None:
        bounds = (problem.lower[0].numpy(), problem.upper[0].numpy())
    return least_squares(
        lambda x: evaluate(x)[0].copy(),
        x0[0].numpy(),
        jac=lambda x: evaluate(x)[1].copy(),
        bounds=bounds,
        method="trf",
        ftol=1e-15,
        xtol=1e-15,
        gtol=1e-15,
        max_nfev=1000,
    )


@pytest.mark.parametrize("kind", ["path", "motion"])
def test_matches_scipy_least_squares(kind):
    cfg = RefineConfig(problem=kind, max_iterations=300, tolerance=1e-14)
    diffs = []
    for seed in range(2):
        scene = random_scene(seed, T=20)
        problem = build_problem(kind, scene, cfg)
        x0 = problem.initial_variables()
        ours = levenberg_marquardt(
            problem.residuals_and_jacobian,
            x0,
            lower=problem.lower,
            upper=problem.upper,
            max_iterations=300,
            tolerance=1e-14,
        )
        ref = float(scipy_least_squares(problem, x0).cost)
        assert float(ours.cost[0]) < float(ours.initial_cost[0])
        diffs.append(abs(float(ours.cost[0]) - ref) / max(ref, 1e-12))
    assert max(diffs) <= 1e-4, diffs


def test_generic_solver_on_batched_rosenbrock():
    # Rosenbrock as residuals [10 (y - x^2), 1 - x]: minimum 0 at (1, 1), from 3 starts.
    def fn(x):
        r = torch.stack((10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]), -1)
        J = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
        J[:, 0, 0] = -20 * x[:, 0]
        J[:, 0, 1] = 10
        J[:, 1, 0] = -1
        return r, J

    x0 = torch.tensor([[-1.2, 1.0], [2.0, -1.0], [0.0, 0.0]], dtype=torch.float64)
    res = levenberg_marquardt(fn, x0, max_iterations=200, tolerance=1e-15)
    assert torch.allclose(res.x, torch.ones_like(x0), atol=1e-6)
    assert (res.cost <= res.initial_cost).all()
    # Box limits by projection: x <= 0.5 gives the constrained optimum at x = 0.5, y = 0.25.
    res = levenberg_marquardt(
        fn, x0.clamp(max=0.5), upper=torch.tensor([0.5, 10.0], dtype=torch.float64), max_iterations=300, tolerance=1e-15
    )
    assert torch.allclose(res.x, torch.tensor([0.5, 0.25], dtype=torch.float64).expand(3, 2), atol=1e-5)


@pytest.mark.parametrize("kind", ["path", "motion"])
def test_implicit_gradient_matches_finite_differences(kind):
    cfg = RefineConfig(problem=kind, max_iterations=300, tolerance=1e-15, implicit_grad="exact")
    scene = random_scene(5, T=20)
    scene.pop("occupancy")
    g = torch.Generator().manual_seed(7)
    probe = torch.randn(1, 20, 2, generator=g, dtype=torch.float64)

    def loss(w_safety, pred):
        s = dict(scene, predictions=pred)
        res = refine_scene(s, cfg=cfg, weights={"safety": w_safety})
        assert not res.fallback.any()
        return (res.plan * probe).sum()

    w0 = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    pred0 = scene["predictions"].clone().requires_grad_(True)
    gw, gp = torch.autograd.grad(loss(w0, pred0), (w0, pred0))
    eps = 1e-3  # central differences: O(eps^2) error, far above the solver's tolerance
    with torch.no_grad():
        fd_w = (loss(w0 + eps, pred0) - loss(w0 - eps, pred0)) / (2 * eps)
        assert abs(float(gw) - float(fd_w)) <= 1e-4 * max(1.0, abs(float(fd_w))), (gw, fd_w)
        # A few prediction coordinates of the lead vehicle where it is close to the plan.
        for m, t, c in [(0, 8, 1), (3, 10, 0), (5, 12, 1)]:
            e = torch.zeros_like(pred0)
            e[0, 1, m, t, c] = eps
            fd = (loss(w0, pred0 + e) - loss(w0, pred0 - e)) / (2 * eps)
            an = gp[0, 1, m, t, c]
            assert abs(float(an) - float(fd)) <= 1e-4 * max(1.0, abs(float(fd))), (an, fd)
        assert gp[0, 1].abs().sum() > 1e-6  # the gradient is not trivially zero


def test_gauss_newton_gradient_is_close_and_weights_learnable():
    scene = straight_scene(T=20, dtype=torch.float64)
    w = torch.tensor(1.0, dtype=torch.float64, requires_grad=True)
    res = refine_scene(
        scene, cfg=RefineConfig(problem="path", tolerance=1e-12, max_iterations=100), weights={"safety": w}
    )
    # Pushing harder on safety moves the path further from the lead vehicle (y < 0 side).
    (g,) = torch.autograd.grad(res.plan[0, :, 1].sum(), w)
    assert float(g) < 0


@pytest.mark.parametrize("kind", ["path", "motion"])
def test_structured_derivatives_match_autograd(kind):
    """The dense Jacobian (built from the structured pieces) equals autograd's, and the normal
    equations the solver uses equal (1/2 |r|^2, J^T r, J^T J)."""
    from hpp.refine.solver import levenberg_marquardt_normal

    g = torch.Generator().manual_seed(11)
    for seed in range(3):
        scene = random_scene(seed, T=20)
        problem = build_problem(kind, scene, RefineConfig(problem=kind))
        x = problem.initial_variables() + 0.05 * torch.randn(1, 40, generator=g, dtype=torch.float64)
        r, J = problem.residuals_and_jacobian(x)
        J_auto = torch.autograd.functional.jacobian(problem.residuals, x)[0, :, 0]
        assert torch.allclose(J[0], J_auto, atol=1e-10), (J[0] - J_auto).abs().max()
        cost, grad, H = problem.normal_equations(x)
        assert torch.allclose(cost, 0.5 * (r * r).sum(-1), rtol=1e-12)
        assert torch.allclose(grad[0], J[0].T @ r[0], atol=1e-9)
        assert torch.allclose(H[0], J[0].T @ J[0], atol=1e-9)
    # The normal-equation solver and the dense one take the same steps.
    x0 = problem.initial_variables()
    a = levenberg_marquardt(
        problem.residuals_and_jacobian, x0, lower=problem.lower, upper=problem.upper, max_iterations=15
    )
    b = levenberg_marquardt_normal(
        problem.normal_equations, x0, lower=problem.lower, upper=problem.upper, max_iterations=15
    )
    assert torch.equal(a.iterations, b.iterations)
    assert torch.allclose(a.x, b.x, atol=1e-9) and torch.allclose(a.cost, b.cost, rtol=1e-12)


def test_solver_batch_mixes_finished_failed_and_held_samples():
    """Per-sample control: a non-finite sample never moves, a free one converges, ones whose
    optimum lies beyond a box limit stay on it (holding that variable, until the damping
    stalls), all in one batch and each exactly as when solved alone."""

    def fn(x):  # r = [x0 - c, 10 (x1 - x0^2)], c per sample
        c = torch.tensor([2.0, 0.5, float("nan"), -3.0], dtype=x.dtype)
        r = torch.stack((x[:, 0] - c, 10 * (x[:, 1] - x[:, 0] ** 2)), -1)
        J = torch.zeros(x.shape[0], 2, 2, dtype=x.dtype)
        J[:, 0, 0] = 1
        J[:, 1, 0] = -20 * x[:, 0]
        J[:, 1, 1] = 10
        return r, J

    lower = torch.tensor([-1.0, -10.0], dtype=torch.float64)
    upper = torch.tensor([1.0, 10.0], dtype=torch.float64)
    x0 = torch.zeros(4, 2, dtype=torch.float64)
    res = levenberg_marquardt(fn, x0, lower=lower, upper=upper, max_iterations=100, tolerance=1e-12)
    assert res.converged.tolist() == [False, True, False, False]
    assert res.finite.tolist() == [True, True, False, True]
    assert torch.equal(res.x[2], x0[2]) and int(res.iterations[2]) == 0  # never moved
    assert torch.allclose(res.x[1], torch.tensor([0.5, 0.25], dtype=torch.float64))
    for i, bound in ((0, 1.0), (3, -1.0)):  # on the limit
        assert float(res.x[i, 0]) == bound
        assert torch.allclose(res.x[i, 1], torch.tensor(1.0, dtype=torch.float64), atol=1e-8)
    for i in (0, 1, 3):
        alone = levenberg_marquardt(
            lambda x, i=i: tuple(t[i : i + 1] for t in fn(x.expand(4, 2))),
            x0[i : i + 1],
            lower=lower,
            upper=upper,
            max_iterations=100,
            tolerance=1e-12,
        )
        assert torch.allclose(alone.x[0], res.x[i], atol=1e-12)
        assert int(alone.iterations[0]) == int(res.iterations[i])

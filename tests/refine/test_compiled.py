"""The compiled (numba) motion solver against the torch one: the same normal equations, the same
iterations and optimum, and refine_plan gives the same plan with either backend."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hpp.refine import RefineConfig, compiled, levenberg_marquardt_normal
from hpp.refine.context import GridGeometry
from hpp.refine.problems import build_problem
from tests.helpers.refine import min_distance_to_agent, refine_scene, scene_context, straight_scene

pytestmark = pytest.mark.skipif(not compiled.available(), reason="numba is not installed")

GRID = GridGeometry(occupancy_frames=(10, 20, 30), pixels_per_meter=1.0, ego_row=20, ego_col=20)
SOLVER = dict(
    max_iterations=25,
    tolerance=1e-9,
    damping_init=1e-3,
    damping_min=1e-7,
    damping_max=1e7,
    damping_up=10.0,
    damping_down=0.3,
)


def mixed_batch(seed: int = 0) -> dict:
    """Four float64 samples that between them take every branch of the kernel: a stop line
    (sample 0), a route with a gap (1), no route at all (2), a slow ego that brakes to a
    standstill (3, the reflected speed), occupancy and mode sources everywhere."""
    g = torch.Generator().manual_seed(seed)
    scene = straight_scene(B=4, T=30, dtype=torch.float64)
    scene["predictions"][:, 1] += 0.4 * torch.randn(scene["predictions"][:, 1].shape, generator=g, dtype=torch.float64)
    scene["scores"] = torch.softmax(torch.randn(4, 3, 6, generator=g, dtype=torch.float64), -1)
    # A gently curving route (so the Frenet patches blend), with a gap in sample 1.
    route = scene["route"]
    route[..., 1] = 0.002 * route[..., 0].clamp_min(0) ** 2
    scene["route_valid"][1, 40:44] = False
    scene["route_valid"][2] = False
    scene["route_speed_limit"][:, 50:] = 0.0  # unknown limit further on
    scene["route_stop_s"] = torch.tensor([18.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    scene["route_stop_valid"] = torch.tensor([True, False, False, False])
    scene["ego_status"][3] = torch.tensor([1.0, 0.0, 1.0, -2.0, 0.0], dtype=torch.float64)
    occ = torch.zeros(4, 3, 40, 40, dtype=torch.float64)
    occ[:, :, 8:11, 18:21] = 0.3 + 0.6 * torch.rand(4, 3, 3, 3, generator=g, dtype=torch.float64)
    scene["occupancy"] = occ
    return scene


def _problem(scene: dict, cfg: RefineConfig = RefineConfig()):
    problem, _, _ = build_problem(scene["plan"], scene_context(scene), cfg, GRID)
    return problem


def _points(problem, g: torch.Generator) -> list[torch.Tensor]:
    """The warm start, a random perturbation of it, hard braking (speed reflected at 0), and
    braking then coasting at a standstill (ties in the running minimum of the speed)."""
    x0 = problem.initial_variables()
    brake = x0.clone()
    brake[:, 0::2] = -6.0
    stand = brake.clone()
    stand[:, 2 * 12 :: 2] = 0.0
    return [x0, x0 + 0.1 * torch.randn(x0.shape, generator=g, dtype=x0.dtype), brake, stand]


@pytest.mark.parametrize("case", ["mixed", "no_sources", "no_route"])
def test_normal_equations_equal_the_torch_ones(case):
    scene = mixed_batch()
    if case == "no_sources":
        scene["predictions"] = scene["occupancy"] = None
    if case == "no_route":
        scene["route"] = None
    problem = _problem(scene)
    if case == "mixed":  # the branches mixed_batch is meant to reach
        assert bool(problem.ctx.stop_valid[0]) and not problem.ctx.frenet._gapless
        assert problem.ctx.frenet.has_route.tolist() == [True, True, False, True]
        assert problem.sources.num_sources > 0
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for x in _points(problem, g):
            cost, grad, H = problem.normal_equations(x)
            c2, g2, H2 = compiled.motion_normal_equations(problem, x)
            np.testing.assert_allclose(c2, cost.numpy(), rtol=1e-11)
            np.testing.assert_allclose(g2, grad.numpy(), rtol=1e-9, atol=1e-9 * np.abs(g2).max())
            np.testing.assert_allclose(H2, H.numpy(), rtol=1e-9, atol=1e-10 * np.abs(H2).max())


def test_the_brake_point_really_reflects_the_speed():
    """The braking point of the tests above exercises the reflected-speed branch."""
    problem = _problem(mixed_batch())
    x = _points(problem, torch.Generator().manual_seed(1))[2]
    speed = problem.states(x)[..., 3]
    assert (speed[3] == 0).any() and (speed >= 0).all()


def test_solves_equal_the_torch_solver():
    problem = _problem(mixed_batch())
    x0 = problem.initial_variables()
    ref = levenberg_marquardt_normal(problem.normal_equations, x0, lower=problem.lower, upper=problem.upper, **SOLVER)
    out = compiled.solve_motion(problem, x0, **SOLVER)
    assert torch.equal(out.iterations, ref.iterations) and torch.equal(out.converged, ref.converged)
    assert torch.allclose(out.cost, ref.cost, rtol=1e-9)
    assert torch.allclose(out.initial_cost, ref.initial_cost, rtol=1e-12)
    assert torch.allclose(out.x, ref.x, atol=1e-7)
    assert bool(out.finite.all()) and bool((out.cost < out.initial_cost).all())
    # Some controls end on their box limits (held variables are exercised).
    on_limit = (out.x <= problem.lower + 1e-12) | (out.x >= problem.upper - 1e-12)
    assert bool(on_limit.any())


def test_non_finite_start_is_reported_not_solved():
    problem = _problem(mixed_batch())
    x0 = problem.initial_variables()
    x0[1, 5] = float("nan")
    out = compiled.solve_motion(problem, x0, **SOLVER)
    assert out.finite.tolist() == [True, False, True, True]
    assert int(out.iterations[1]) == 0


def test_refine_plan_is_the_same_with_either_backend():
    scene = straight_scene()
    torch_run = refine_scene(scene, cfg=RefineConfig(solver_backend="torch"))
    compiled_run = refine_scene(scene, cfg=RefineConfig(solver_backend="compiled"))
    assert torch.allclose(torch_run.plan, compiled_run.plan, atol=2e-3)
    assert torch.allclose(torch_run.final_cost, compiled_run.final_cost, rtol=1e-3)
    assert not bool(compiled_run.fallback.any())
    # Still the avoidance the field asks for (the unrefined plan drives through the lead car).
    assert (
        float(min_distance_to_agent(compiled_run.plan, scene["predictions"]))
        > float(min_distance_to_agent(scene["plan"], scene["predictions"])) + 1.0
    )


def test_auto_picks_the_compiled_backend_on_cpu_for_the_motion_problem():
    from hpp.refine.refine import use_compiled_solver

    cpu = torch.device("cpu")
    assert use_compiled_solver(RefineConfig(), cpu)
    assert not use_compiled_solver(RefineConfig(problem="path"), cpu)
    assert not use_compiled_solver(RefineConfig(solver_backend="torch"), cpu)
    with pytest.raises(ValueError, match="motion problem only"):
        RefineConfig(problem="path", solver_backend="compiled")


def test_the_kernel_reads_the_problem_through_its_public_interface_only():
    """The compiled backend imports neither the entry point (no refine <-> compiled cycle) nor
    any private attribute of the problem or the Frenet frame: it gets
    ``MotionProblem.kernel_constants()`` (which holds ``FrenetFrame.kernel_tables()``)."""
    import ast
    import inspect
    import re

    source = inspect.getsource(compiled)
    imported = {node.module for node in ast.walk(ast.parse(source)) if isinstance(node, ast.ImportFrom) and node.module}
    assert "hpp.refine.refine" not in imported
    assert not re.search(r"(problem|frenet|ctx)\._[a-z]", source)
    constants = _problem(mixed_batch()).kernel_constants()
    assert constants.frenet is not None and constants.source_neg_gamma.shape[1] == 2


def test_accel_reference_plan_in_both_backends():
    """``accel_reference="plan"``: the accel residual is measured from the plan's own
    acceleration (its speed differences from the current speed), the same in both backends,
    and it moves the optimum of a plan that speeds up."""
    scene = mixed_batch()
    steps = scene["plan"].shape[1]
    scene["plan"][..., 0] *= 1 + 0.03 * torch.arange(steps, dtype=scene["plan"].dtype)  # accelerating
    cfg = RefineConfig(accel_reference="plan")
    problem = _problem(scene, cfg)
    plain = _problem(scene)
    v = torch.cat((problem.ctx.initial_state[:, 3:4].clamp_min(0), problem.ctx.plan_speed), 1)
    expected = (torch.diff(v, dim=1) / cfg.dt).clamp(cfg.min_accel, cfg.max_accel)
    torch.testing.assert_close(problem._offset[:, 4], expected)
    assert bool((plain._offset[:, 4] == 0).all()) and not bool((expected == 0).all())
    with torch.no_grad():
        for x in _points(problem, torch.Generator().manual_seed(2)):
            cost, grad, H = problem.normal_equations(x)
            c2, g2, H2 = compiled.motion_normal_equations(problem, x)
            np.testing.assert_allclose(c2, cost.numpy(), rtol=1e-11)
            np.testing.assert_allclose(g2, grad.numpy(), rtol=1e-9, atol=1e-9 * np.abs(g2).max())
            # Same Hessian as the default: the reference is a constant offset.
            H_plain = plain.normal_equations(x)[2].numpy()
            np.testing.assert_allclose(H2, H_plain, rtol=1e-9, atol=1e-10 * np.abs(H2).max())
    x0 = problem.initial_variables()
    out = compiled.solve_motion(problem, x0, **SOLVER)
    out_plain = compiled.solve_motion(plain, plain.initial_variables(), **SOLVER)
    assert bool(out.finite.all()) and not torch.allclose(out.x, out_plain.x, atol=1e-3)


def test_accel_reference_is_checked():
    with pytest.raises(ValueError, match="accel_reference"):
        RefineConfig(accel_reference="plan_speed")

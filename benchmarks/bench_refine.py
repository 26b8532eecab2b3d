"""Benchmark of the refinement (issue 5): 50-step MPC, 20 iterations, 10 agents x 6 modes and
a realistic occupancy grid, batch 1 and 32, on 2 CPU threads, for both solver backends (the
compiled numba kernel, the default on CPU, and the batched torch solver); agreement with scipy;
and the before/after PNG of the avoidance scene.

Timings are the median (and min) of repeated calls of ``refine_plan`` (setup included); the
machine's load average before and after is recorded, as other work on the machine skews them.
The JSON's top-level batch1/batch32 are the default backend's. Theseus is compared when it
imports; it is not a dependency (it needs SuiteSparse: ``apt-get install libsuitesparse-dev``,
``pip install scikit-sparse==0.4.16 theseus-ai``).

    .venv/bin/python benchmarks/bench_refine.py [--json PATH] [--png PATH] [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from hpp.refine import (  # noqa: E402
    GridGeometry,
    RefineConfig,
    RefineContext,
    compiled,
    levenberg_marquardt_normal,
    refine_plan,
)
from hpp.refine.problems import build_problem  # noqa: E402
from hpp.refine.refine import use_compiled_solver  # noqa: E402

T, NUM_AGENTS, NUM_MODES, DT = 50, 11, 6, 0.1
GRID = GridGeometry()  # WOMD planning preset: 128 x 128 at 2 px/m, frames 5..50


def make_scenes(B: int, seed: int = 0) -> dict:
    """Curved road, ego at 10 m/s, 10 agents x 6 modes around it, occupancy blobs for them."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(1, T + 1) * DT
    R = 120
    s = torch.arange(R, dtype=torch.float32) - 10.0
    curv = (torch.rand(B, 1, generator=g) - 0.5) * 0.02  # radius >= 50 m
    heading = curv * s.clamp_min(0)
    route = torch.zeros(B, R, 5)
    route[..., 0] = torch.cumsum(torch.cos(heading), 1) - 10.0
    route[..., 1] = torch.cumsum(torch.sin(heading), 1)
    route[..., 2], route[..., 3], route[..., 4] = heading, curv.expand(B, R), s
    speed = 10.0
    idx = (speed * t).long().clamp(max=R - 1) + 10
    plan = route[:, idx, :2].clone()  # along the route
    pred = torch.zeros(B, NUM_AGENTS, NUM_MODES, T, 2)
    pred[:, 0] = plan[:, None]
    start = torch.rand(B, NUM_AGENTS, 1, 1, 2, generator=g) * torch.tensor([50.0, 16.0]) - torch.tensor([5.0, 8.0])
    vel = (torch.rand(B, NUM_AGENTS, NUM_MODES, 1, 2, generator=g) - 0.5) * torch.tensor([16.0, 3.0])
    pred[:, 1:] = (start + vel * t[:, None])[:, 1:]
    scores = torch.softmax(torch.randn(B, NUM_AGENTS, NUM_MODES, generator=g), -1)
    agent_valid = torch.ones(B, NUM_AGENTS, dtype=torch.bool)
    occ = torch.zeros(B, len(GRID.occupancy_frames), 128, 128)
    for f, step in enumerate(GRID.occupancy_frames):  # 4.5 x 2 m boxes
        centre = (pred[:, 1:, :, step - 1] * scores[:, 1:, :, None]).sum(2)  # (B, 10, 2)
        rows = (GRID.ego_row - centre[..., 0] * GRID.pixels_per_meter).round().long()
        cols = (GRID.ego_col - centre[..., 1] * GRID.pixels_per_meter).round().long()
        for dr in range(-4, 5):
            for dc in range(-2, 2):
                r, c = rows + dr, cols + dc
                ok = (r >= 0) & (r < 128) & (c >= 0) & (c < 128)
                b, a = torch.nonzero(ok, as_tuple=True)
                occ[b, f, r[b, a], c[b, a]] = 0.3 + 0.6 * torch.rand(len(b), generator=g)
    ego_status = torch.tensor([[speed, 0.0, speed, 0.0, 0.0]]).repeat(B, 1)
    boxes = torch.zeros(B, NUM_AGENTS, 5)  # the agents now (t = 0)
    boxes[..., :2] = pred[:, :, 0, 0] - vel[:, :, 0, 0] * DT
    boxes[..., 3], boxes[..., 4] = 4.5, 2.0
    sigmas = 0.3 + 0.1 * t[None, None, None, :, None].expand(B, NUM_AGENTS, NUM_MODES, T, 2)
    return dict(
        plan=plan,
        predictions=pred,
        scores=scores,
        sigmas=sigmas.contiguous(),
        agent_valid=agent_valid,
        agent_boxes=boxes,
        occupancy=occ,
        route=route,
        route_valid=torch.ones(B, R, dtype=torch.bool),
        route_speed_limit=torch.full((B, R), 13.0),
        route_stop_s=torch.zeros(B),
        route_stop_valid=torch.zeros(B, dtype=torch.bool),
        ego_status=ego_status,
    )


def split_scene(scene: dict) -> tuple[torch.Tensor, RefineContext]:
    """``(plan, RefineContext)`` of a :func:`make_scenes` dict."""
    return scene["plan"], RefineContext(**{k: v for k, v in scene.items() if k != "plan"})


def time_refine(B: int, cfg: RefineConfig, repeats: int) -> dict:
    scenes = make_scenes(B)
    plan, context = split_scene(scenes)
    load_before = os.getloadavg()
    with torch.no_grad():
        refine_plan(plan, context, cfg=cfg, grid=GRID)  # warm-up
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = refine_plan(plan, context, cfg=cfg, grid=GRID)
            times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    occupied = int((scenes["occupancy"] > cfg.occupancy_threshold).sum() / (B * 10))
    return {
        "ms_per_scene": 1000 * med / B,
        "ms_per_batch": 1000 * med,
        "ms_per_scene_min": 1000 * min(times) / B,
        "repeats": repeats,
        "iterations": int(res.iterations.max()),
        "mean_iterations": float(res.iterations.float().mean()),
        "fallbacks": res.num_fallback,
        "cost_reduction": float((1 - res.final_cost / res.initial_cost).mean()),
        "occupied_cells_per_frame": occupied,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
    }


def network_forward_ms(reps: int = 5) -> dict:
    """The HPP network's batch-1 forward time at the WOMD planning geometry (the refinement's
    scenes), measured in this run so the two can be compared on the same machine."""
    from bench_model import bench_one

    return bench_one("womd_planning", 1, reps, breakdown=False)


def float64_problem(seed: int, cfg: RefineConfig):
    """The motion problem refine_plan would solve for ``make_scenes(1, seed)``, in float64."""
    sc = {k: (v.double() if v.is_floating_point() else v) for k, v in make_scenes(1, seed).items()}
    problem, _, _ = build_problem(*split_scene(sc), cfg, GRID)
    return problem


def scipy_agreement(cfg: RefineConfig, num: int = 1) -> dict:
    """Same float64 problems, our LM (converged, and capped at 20 iterations) vs scipy trf."""
    from scipy.optimize import least_squares

    diffs, diffs20, diffs_kernel, t_scipy, statuses, nfevs = [], [], [], [], [], []
    for seed in range(num):
        problem = float64_problem(seed + 1, cfg)
        x0 = problem.initial_variables()
        # Ours: the solver refine_plan runs (normal equations from the structured derivatives);
        # scipy gets the dense residual Jacobian.
        ours = levenberg_marquardt_normal(
            problem.normal_equations, x0, lower=problem.lower, upper=problem.upper, max_iterations=300, tolerance=1e-14
        )
        ours20 = levenberg_marquardt_normal(
            problem.normal_equations,
            x0,
            lower=problem.lower,
            upper=problem.upper,
            max_iterations=20,
            tolerance=cfg.tolerance,
        )
        kernel = None
        if compiled.available():
            kernel = compiled.solve_motion(problem, x0, **cfg.solver_kwargs(max_iterations=300, tolerance=1e-14))
        cache = {}

        def ev(x):
            k = x.tobytes()
            if k not in cache:
                cache.clear()
                r, J = problem.residuals_and_jacobian(torch.from_numpy(x.copy())[None])
                cache[k] = (r[0].numpy(), J[0].numpy())
            return cache[k]

        t0 = time.perf_counter()
        ref = least_squares(
            lambda x: ev(x)[0].copy(),
            x0[0].numpy(),
            jac=lambda x: ev(x)[1].copy(),
            bounds=(problem.lower[0].numpy(), problem.upper[0].numpy()),
            method="trf",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
            max_nfev=4000,
        )
        t_scipy.append(time.perf_counter() - t0)
        # The reference must itself have converged (status > 0: a tolerance was met; 0: it ran
        # out of evaluations: with the footprint and interpolated frames 1,000 at 1e-15 were
        # not enough).
        statuses.append(int(ref.status))
        nfevs.append(int(ref.nfev))
        diffs.append(abs(float(ours.cost[0]) - ref.cost) / max(ref.cost, 1e-12))
        diffs20.append((float(ours20.cost[0]) - ref.cost) / max(ref.cost, 1e-12))
        if kernel is not None:
            diffs_kernel.append(abs(float(kernel.cost[0]) - ref.cost) / max(ref.cost, 1e-12))
    return {
        "rel_cost_diff_converged": max(diffs + diffs_kernel),
        "rel_cost_diff_converged_torch": max(diffs),
        "rel_cost_diff_converged_compiled": max(diffs_kernel) if diffs_kernel else None,
        "rel_cost_excess_20_iterations": max(diffs20),
        "scipy_ms_per_problem": 1000 * statistics.median(t_scipy),
        "scipy_status": statuses,
        "scipy_nfev": nfevs,
    }


def theseus_comparison(cfg: RefineConfig, seeds=(5, 6, 7)) -> dict | None:
    """Theseus (``theseus-ai``) on the identical problem, when it imports: the same residual
    function (``MotionProblem.residuals``) as an ``AutoDiffCostFunction`` (vmap Jacobians) over
    the 2T controls, its Levenberg-Marquardt with ellipsoidal adaptive damping (as ours:
    lambda diag(H)) and its dense Cholesky solver, float64, batch 1: Theseus's vmap Jacobians
    evaluate the residuals per sample, which our problems, built for a whole batch, do not
    support, and its dense batch Jacobian for batch 32 would take 37 GB. Theseus has no box
    limits, so the limits are widened until none is active (checked) and both solve the same
    unconstrained problem. Timing: 20 iterations each. Answer: both run to convergence from the
    same start and the costs are compared (the problem is not convex: they may end in different
    local minima). Returns ``None`` when theseus does not import (it needs SuiteSparse)."""
    try:
        import theseus as th
    except Exception:
        return None
    # functorch warns that cummin's backward and clamp_ have no batching rule (it loops instead).
    warnings.filterwarnings("ignore", message="There is a performance drop")
    wide = cfg.with_(min_accel=-50.0, max_accel=50.0, max_steer=1.4)
    rows = []
    for seed in seeds:
        problem = float64_problem(seed, wide)
        x0 = problem.initial_variables()
        cost_fn = th.AutoDiffCostFunction(
            [th.Vector(tensor=x0.clone(), name="controls")],
            lambda optim_vars, aux_vars: problem.residuals(optim_vars[0].tensor),
            problem.residuals(x0).shape[1],
            name="motion",
            autograd_mode="vmap",
            cost_weight=th.ScaleCostWeight(torch.ones((), dtype=torch.float64)),
        )
        objective = th.Objective(dtype=torch.float64)
        objective.add(cost_fn)

        def run_theseus(iterations: int) -> torch.Tensor:
            layer = th.TheseusLayer(
                th.LevenbergMarquardt(
                    objective, max_iterations=iterations, abs_err_tolerance=0.0, rel_err_tolerance=0.0
                )
            )
            with torch.no_grad():
                values, info = layer.forward(
                    {"controls": x0.clone()},
                    optimizer_kwargs=dict(
                        damping=cfg.damping_init,
                        adaptive_damping=True,
                        ellipsoidal_damping=True,
                        track_best_solution=True,
                    ),
                )
            return info.best_solution["controls"] if info.best_solution else values["controls"]

        def run_ours(iterations: int, tolerance: float):
            return compiled.solve_motion(
                problem, x0, **cfg.solver_kwargs(max_iterations=iterations, tolerance=tolerance)
            )

        def ms(fn, repeats: int) -> float:
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
            return 1000 * statistics.median(times)

        run_ours(20, cfg.tolerance)  # warm
        ours_ms = ms(lambda: run_ours(20, cfg.tolerance), 5)
        theseus_ms = ms(lambda: run_theseus(20), 1)
        x_th = run_theseus(100)
        cost_th = float(0.5 * problem.residuals(x_th).square().sum())
        best = run_ours(300, 1e-14)
        on_limit = lambda x: bool(((x <= problem.lower + 1e-9) | (x >= problem.upper - 1e-9)).any())  # noqa: E731
        rows.append(
            {
                "seed": seed,
                "ours_ms": ours_ms,
                "theseus_ms": theseus_ms,
                "ratio": theseus_ms / ours_ms,
                "cost_initial": float(best.initial_cost[0]),
                "cost_converged_ours": float(best.cost[0]),
                "cost_converged_theseus": cost_th,
                "rel_cost_diff_converged": abs(cost_th - float(best.cost[0])) / float(best.cost[0]),
                "limits_active": on_limit(best.x) or on_limit(x_th),
            }
        )
    return {"ratio": statistics.median(r["ratio"] for r in rows), "per_seed": rows}


def avoidance_png(path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tests.helpers.refine import min_distance_to_agent, refine_scene, straight_scene

    scene = straight_scene()
    fig, ax = plt.subplots(figsize=(10, 3.8))
    lead = scene["predictions"][0, 1, :, :30]
    for m in range(lead.shape[0]):
        ax.plot(
            lead[m, :, 0],
            lead[m, :, 1],
            color="tab:red",
            alpha=0.4,
            lw=1,
            label="lead vehicle modes" if m == 0 else None,
        )
    before = scene["plan"][0]
    d0 = float(min_distance_to_agent(scene["plan"], scene["predictions"]))
    ax.plot(before[:, 0], before[:, 1], "o-", ms=3, color="gray", label=f"network plan (min dist {d0:.2f} m)")
    for problem, color in (("path", "tab:blue"), ("motion", "tab:green")):
        res = refine_scene(scene, cfg=RefineConfig(problem=problem))
        d = float(min_distance_to_agent(res.plan, scene["predictions"]))
        ax.plot(
            res.plan[0, :, 0],
            res.plan[0, :, 1],
            "o-",
            ms=3,
            color=color,
            label=f"refined, {problem} problem (min dist {d:.2f} m)",
        )
    for t in (9, 19, 29):
        ax.annotate(f"t={t + 1}", (float(lead[0, t, 0]), float(lead[0, t, 1]) + 0.2), fontsize=7)
    ax.set_xlabel("x [m] (forward)")
    ax.set_ylabel("y [m] (left)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("Refinement around a slower predicted vehicle ahead (straight road)")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", default=None)
    ap.add_argument("--png", default="benchmarks/out/refine_avoidance.png")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = RefineConfig(problem="motion", max_iterations=20)
    default = "compiled" if use_compiled_solver(cfg, torch.device("cpu")) else "torch"
    backends = ["compiled", "torch"] if compiled.available() else ["torch"]
    by_backend = {}
    for backend in backends:
        bcfg = cfg.with_(solver_backend=backend)
        by_backend[backend] = {
            "batch1": time_refine(1, bcfg, max(args.repeats, 15)),
            "batch32": time_refine(32, bcfg, 3),
        }
    results = by_backend[default]
    network = network_forward_ms()
    agree = scipy_agreement(cfg)
    theseus = theseus_comparison(cfg)
    theseus_ratio = None if theseus is None else theseus["ratio"]
    print(
        f"threads={torch.get_num_threads()}  T={T}  agents={NUM_AGENTS - 1}x{NUM_MODES} modes  "
        f"occupied cells/frame~{results['batch1']['occupied_cells_per_frame']}"
    )
    print(
        f"{'backend':>9} {'batch':>6} {'ms/scene':>9} {'ms/batch':>9} {'max it':>7} {'mean it':>8}"
        f" {'fallbacks':>9} {'cost red.':>9}"
    )
    for backend, rows in by_backend.items():
        for name, r in rows.items():
            print(
                f"{backend:>9} {name[5:]:>6} {r['ms_per_scene']:9.2f} {r['ms_per_batch']:9.2f}"
                f" {r['iterations']:7d} {r['mean_iterations']:8.1f} {r['fallbacks']:9d}"
                f" {r['cost_reduction']:9.3f}   (min {r['ms_per_scene_min']:.2f} ms/scene; load"
                f" {r['loadavg_before'][0]:.2f} -> {r['loadavg_after'][0]:.2f})"
            )
    print(
        f"network forward (womd_planning, batch 1, same run): {network['latency_ms']:.1f} ms; "
        f"refinement at batch 1 = {results['batch1']['ms_per_scene'] / network['latency_ms']:.3f}x of it"
    )
    kernel_diff = agree["rel_cost_diff_converged_compiled"]
    print(
        f"scipy trf: rel cost diff (ours converged: torch "
        f"{agree['rel_cost_diff_converged_torch']:.2e}, compiled "
        f"{'n/a' if kernel_diff is None else format(kernel_diff, '.2e')}), "
        f"excess at 20 iterations {agree['rel_cost_excess_20_iterations']:.2e}, "
        f"scipy {agree['scipy_ms_per_problem']:.1f} ms/problem "
        f"(status {agree['scipy_status']}, {agree['scipy_nfev']} evaluations)"
    )
    if min(agree["scipy_status"]) <= 0:
        print("WARNING: scipy did not converge; the agreement number is not meaningful")
    if theseus is None:
        print("theseus: not importable here (theseus-ai needs SuiteSparse to build); ratio null")
    else:
        for r in theseus["per_seed"]:
            print(
                f"theseus, scene {r['seed']}: {r['theseus_ms']:.0f} ms vs ours {r['ours_ms']:.2f} ms"
                f" (20 iterations, batch 1) -> {r['ratio']:.0f}x; converged cost {r['cost_converged_theseus']:.3f}"
                f" vs ours {r['cost_converged_ours']:.3f} (start {r['cost_initial']:.0f}; limits active: "
                f"{r['limits_active']})"
            )
    avoidance_png(args.png)
    print(f"wrote {args.png}")
    if args.json:
        out = {
            "batch1": {
                "ms_per_scene": results["batch1"]["ms_per_scene"],
                "iterations": results["batch1"]["iterations"],
            },
            "batch32": {
                "ms_per_scene": results["batch32"]["ms_per_scene"],
                "iterations": results["batch32"]["iterations"],
            },
            "scipy_rel_cost_diff": agree["rel_cost_diff_converged"],
            "theseus_ratio": theseus_ratio,
            "backend": default,
            "network_forward_batch1_ms": network["latency_ms"],
            "details": {**results, "by_backend": by_backend, "scipy": agree, "theseus": theseus},
        }
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

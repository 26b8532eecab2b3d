"""Configuration of the hybrid-prediction-guided refinement (paper Sec. III-F, eq. 15).

The refinement minimises ``1/2 * sum_i || w_i * c_i ||^2`` over the plan (path problem) or over
the controls of a kinematic bicycle model (motion problem). Every field below is documented; the
defaults are the nuScenes refinement's fields (sigma = 1 m, alpha = 5) and DIPP-style
comfort/rule weights.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

#: Names of the weights in :class:`RefineConfig` (``w_<name>``) that can be overridden by
#: tensors (e.g. learnable weights) in :func:`hpp.refine.refine_plan`.
WEIGHT_NAMES = ("safety", "anchor", "smooth", "progress", "accel", "jerk", "steer",
                "steer_rate", "lat_accel", "lane", "heading", "speed_limit", "stop")


@dataclass(frozen=True)
class RefineConfig:
    """Hyper-parameters of :func:`hpp.refine.refine_plan`.

    Problem and guidance switches:
        problem: ``"path"`` optimises the plan's xy directly (safety + anchor + smoothness);
            ``"motion"`` is an MPC over controls ``u = [a, delta]`` of the kinematic bicycle
            model with all costs (Frenet-frame rule costs where a route exists).
        use_occupancy: occupancy guidance on/off (Table 11 ablation).
        motion_guidance: ``"full"`` every mode of every agent weighted by its probability,
            ``"most_likely"`` only each agent's most likely mode (weight 1), ``"none"`` off.
        scores_are_logits: ``True`` softmax the scores, ``False`` use them as probabilities,
            ``None`` auto-detect per agent (probabilities when they are in [0, 1] and sum to 1).

    Safety fields (paper's c^safe; phi(d) = alpha * exp(-d^2 / (2 sigma^2))):
        sigma_occupancy, alpha_occupancy: field of each occupied cell (weighted by its
            probability).
        sigma_motion, alpha_motion: field of each predicted mode point (weighted by the mode's
            probability).
        d1_occupancy: only cells within D1 metres of the *input* plan point of the same step
            count (the mask is fixed during the optimisation so the cost stays smooth).
        d2_motion: the same for predicted mode points (D2).
        occupancy_top_k: occupied cells kept per occupancy frame (top-K probabilities), bounds
            the work per step.
        occupancy_threshold: cells at or below this probability are ignored.

    Weights (w_i of eq. 15; residuals are scaled by them, so the cost grows with w_i^2):
        w_safety: safety field residual per step.
        w_anchor: distance to the network plan per step (keeps the refinement local; the path
            problem needs it to be well posed, as in UniAD's collision optimiser).
        w_smooth: second difference of positions (path problem only).
        w_progress: speed minus the target speed (the route's speed limit, else the plan's).
        w_accel, w_jerk, w_steer, w_steer_rate, w_lat_accel: comfort terms.
        w_lane: lateral offset d from the route centre (Frenet).
        w_heading: heading error to the route tangent (Frenet).
        w_speed_limit: speed above the route's speed limit (known limits only).
        w_stop: arc length past the red-light stop line (when one is on the route).

    Vehicle model and limits:
        dt: step length of the plan in seconds (WOMD 0.1).
        wheelbase: bicycle model wheelbase in metres.
        max_accel, min_accel: box limits on the acceleration (m/s^2), enforced by projection.
        max_steer: box limit on |delta| (rad), enforced by projection.
        stop_margin_m: the ego reference point must stay this far before the stop line.

    Solver (batched Levenberg-Marquardt):
        max_iterations: iteration cap.
        tolerance: convergence when the relative cost decrease of an accepted step and the
            relative step size are both below it.
        damping_init: initial LM damping lambda (relative to diag(J^T J)).
        damping_min, damping_max: clamp of lambda; a sample whose lambda reaches damping_max
            has stalled and stops.
        damping_up, damping_down: lambda factors after a rejected / accepted step.
        implicit_grad: ``"gauss_newton"`` backward through one Gauss-Newton step at the
            optimum (cheap, Theseus-style approximation); ``"exact"`` implicit function
            theorem with the exact Hessian; ``"none"`` no gradient through the solver.
        solver_backend: who runs the solver's iterations. ``"torch"``: the batched torch
            solver, on the inputs' device, in their dtype. ``"compiled"``: the numba kernel of
            :mod:`hpp.refine.compiled` (motion problem only, on the CPU in float64; ~4x faster
            at batch 1, where eager torch is bound by its per-op overhead). ``"auto"``
            (default): compiled for the motion problem on CPU tensors when numba imports,
            torch otherwise. Gradients are the same either way (the implicit step is torch).
    """
    problem: Literal["path", "motion"] = "motion"
    use_occupancy: bool = True
    motion_guidance: Literal["full", "most_likely", "none"] = "full"
    scores_are_logits: bool | None = None

    sigma_occupancy: float = 1.0
    alpha_occupancy: float = 5.0
    sigma_motion: float = 1.0
    alpha_motion: float = 5.0
    d1_occupancy: float = 5.0
    d2_motion: float = 3.0
    occupancy_top_k: int = 256
    occupancy_threshold: float = 0.1

    w_safety: float = 3.0
    w_anchor: float = 0.3
    w_smooth: float = 1.0
    w_progress: float = 0.3
    w_accel: float = 0.3
    w_jerk: float = 0.1
    w_steer: float = 1.0
    w_steer_rate: float = 0.5
    w_lat_accel: float = 0.2
    w_lane: float = 0.5
    w_heading: float = 1.0
    w_speed_limit: float = 1.0
    w_stop: float = 3.0

    dt: float = 0.1
    wheelbase: float = 2.8
    max_accel: float = 4.0
    min_accel: float = -6.0
    max_steer: float = 0.6
    stop_margin_m: float = 2.0

    max_iterations: int = 20
    tolerance: float = 1e-6
    damping_init: float = 1e-3
    damping_min: float = 1e-7
    damping_max: float = 1e7
    damping_up: float = 10.0
    damping_down: float = 0.3
    implicit_grad: Literal["gauss_newton", "exact", "none"] = "gauss_newton"
    solver_backend: Literal["auto", "torch", "compiled"] = "auto"

    def __post_init__(self) -> None:
        if self.problem not in ("path", "motion"):
            raise ValueError(f"problem must be 'path' or 'motion', got {self.problem!r}")
        if self.motion_guidance not in ("full", "most_likely", "none"):
            raise ValueError(f"motion_guidance must be 'full', 'most_likely' or 'none', "
                             f"got {self.motion_guidance!r}")
        if self.implicit_grad not in ("gauss_newton", "exact", "none"):
            raise ValueError(f"bad implicit_grad {self.implicit_grad!r}")
        if self.solver_backend not in ("auto", "torch", "compiled"):
            raise ValueError(f"solver_backend must be 'auto', 'torch' or 'compiled', got "
                             f"{self.solver_backend!r}")
        if self.solver_backend == "compiled" and self.problem != "motion":
            raise ValueError("solver_backend='compiled' implements the motion problem only")
        if self.dt <= 0 or self.wheelbase <= 0:
            raise ValueError("dt and wheelbase must be positive")
        if self.sigma_occupancy <= 0 or self.sigma_motion <= 0:
            raise ValueError("field sigmas must be positive")
        if not self.min_accel < 0 < self.max_accel or self.max_steer <= 0:
            raise ValueError("need min_accel < 0 < max_accel and max_steer > 0")
        if self.max_iterations < 0 or self.occupancy_top_k < 0:
            raise ValueError("max_iterations and occupancy_top_k must be >= 0")

    def solver_kwargs(self, **changes) -> dict:
        """The Levenberg-Marquardt settings as the solvers' keyword arguments
        (:func:`hpp.refine.solver.levenberg_marquardt_normal`,
        :func:`hpp.refine.compiled.solve_motion`), with ``changes`` replacing some."""
        kwargs = dict(max_iterations=self.max_iterations, tolerance=self.tolerance,
                      damping_init=self.damping_init, damping_min=self.damping_min,
                      damping_max=self.damping_max, damping_up=self.damping_up,
                      damping_down=self.damping_down)
        kwargs.update(changes)
        return kwargs

    def weight(self, name: str) -> float:
        """The configured value of weight ``name`` (one of :data:`WEIGHT_NAMES`)."""
        return float(getattr(self, f"w_{name}"))

    def with_(self, **changes) -> "RefineConfig":
        return replace(self, **changes)

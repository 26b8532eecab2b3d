"""Configuration of the hybrid-prediction-guided refinement (paper Sec. III-F, eq. 15).

The refinement minimises ``1/2 * sum_i || w_i * c_i ||^2`` over the plan (path problem) or over
the controls of a kinematic bicycle model (motion problem). Every field below is documented; the
defaults are the nuScenes refinement's fields (alpha = 5, D1 = 5 m, D2 = 3 m; the occupancy
sigma is 0.5 m on top of the footprint circles' own spread, ~0.8 m in all, where UniAD's point ego
has 1 m), DIPP-style comfort/rule weights, and an anchor weight, progress target and occupancy
sigma chosen on training samples (the sweep: ``docs/results/design/refine_tuning_train.md``; what the
earlier defaults gave: ``docs/results/design/design_measurements.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

#: Names of the weights in :class:`RefineConfig` (``w_<name>``) that can be overridden by
#: tensors (e.g. learnable weights) in :func:`hpp.refine.refine_plan`.
WEIGHT_NAMES = (
    "safety",
    "anchor",
    "smooth",
    "progress",
    "accel",
    "jerk",
    "steer",
    "steer_rate",
    "lat_accel",
    "lane",
    "heading",
    "speed_limit",
    "stop",
)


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
        mode_weighting: how the modes' fields add up (``motion_guidance="full"``):
            ``"probability"`` (default, our departure) scales each mode's field by its
            probability, so an agent's fields sum to its expected field whatever M is; ``"paper"``
            is the paper's c^safe, every mode's field at full weight (an agent with M modes
            weighs up to M times one mode).
        scores_are_logits: ``True`` softmax the scores, ``False`` use them as probabilities,
            ``None`` auto-detect per agent (probabilities when they are in [0, 1] and sum to 1).

    Safety fields (paper's c^safe, :mod:`hpp.refine.fields` for the exact forms):
        sigma_occupancy: smoothing (m) of the occupancy field; alpha_occupancy: its value for
            the ego fully inside occupied cells (the cells are area-weighted, so the cost does
            not depend on the grid resolution).
        sigma_motion: sigma (m) of each predicted mode point when the predictions carry no
            sigmas (eq. 8 uses the predicted ones); sigma_motion_min / max clamp the predicted
            ones. alpha_motion: peak of a mode's field (times the mode's probability).
        d1_occupancy: only cells within D1 metres of the *input* plan's footprint at the same
            step count (the mask is fixed during the optimisation so the cost stays smooth).
        d2_motion: the same for predicted mode points (D2, from the agent's edge: its radius is
            added).
        occupancy_threshold: cells at or below this probability are ignored.
        occupancy_max_cells: cap on the occupied cells kept per frame (most probable first).
        footprint_circles: circles on the ego's long axis that make its footprint (1 = a disc).
        footprint_covering: circles whose union covers the ego's box (they overhang its sides);
            default off: circles of the box's width (:func:`hpp.refine.fields.ego_footprint`).
        ego_length, ego_width: footprint size (m) when the context has no ``ego_size``.
        self_margin_m: sources inside the ego's current box grown by this margin are dropped
            (occupancy or modes on the ego's own cells cannot be avoided by moving; they would
            push a stopped ego sideways).
        ignore_followers: our addition (the paper guides with every agent): agents now behind
            the ego in its corridor (rear behind the ego's rear, within
            ``follower_corridor_m`` laterally, heading within 45 deg of the ego's) give no
            safety source: their predictions run into the ego from behind (the joint
            occupancy does not know the ego is there), and braking or swerving for them is
            what gets a slow ego rear-ended. Their occupancy is left out through the
            per-agent occupancy O^A (``RefineContext.agent_occupancy``; without it the joint
            occupancy is used as it is).
        follower_corridor_m: half-width of that corridor (m).

    Weights (w_i of eq. 15; residuals are scaled by them, so the cost grows with w_i^2):
        w_safety: safety field residual per step.
        w_anchor: distance to the network plan per step (keeps the refinement local; the path
            problem needs it to be well posed, as in UniAD's collision optimiser).
        w_smooth: second difference of positions (path problem only).
        w_progress: speed minus the target speed (``progress_target``).
        progress_target: ``"plan"`` (default): the network plan's speed, which already carries
            the driver's intent (traffic, curves, stops); ``"speed_limit"``: the route's speed
            limit where known (DIPP-style progress), else the plan's. Speeding above a known
            limit is ``w_speed_limit``'s either way.
        w_accel, w_jerk, w_steer, w_steer_rate, w_lat_accel: comfort terms.
        accel_reference: what the acceleration term measures from. ``"zero"`` (default,
            DIPP's and the paper's comfort cost): ``w_accel * a_t``. ``"plan"`` (ours):
            ``w_accel * (a_t - a_plan_t)``, with ``a_plan`` the network plan's own acceleration
            (its speed differences from the current speed). Against zero the optimum of a plan
            that speeds up spreads the speed-up over the horizon, slower in the first 0.5 s and
            faster at the end, so 2 Hz replanning never executes the speed: measured in
            ``docs/results/training/womd_small_v3_interim/README.md``.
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
            :mod:`hpp.refine.compiled` (motion problem only, on the CPU in float64; faster
            at small batches, where eager torch is bound by its per-op overhead). ``"auto"``
            (default): compiled for the motion problem on CPU tensors when numba imports,
            torch otherwise. Gradients are the same either way (the implicit step is torch).
    """

    problem: Literal["path", "motion"] = "motion"
    use_occupancy: bool = True
    motion_guidance: Literal["full", "most_likely", "none"] = "full"
    mode_weighting: Literal["probability", "paper"] = "probability"
    scores_are_logits: bool | None = None

    sigma_occupancy: float = 0.5
    alpha_occupancy: float = 5.0
    sigma_motion: float = 1.0
    sigma_motion_min: float = 0.2
    sigma_motion_max: float = 4.0
    alpha_motion: float = 5.0
    d1_occupancy: float = 5.0
    d2_motion: float = 3.0
    occupancy_threshold: float = 0.1
    occupancy_max_cells: int = 4096
    footprint_circles: int = 3
    footprint_covering: bool = False
    ego_length: float = 4.8
    ego_width: float = 2.0
    self_margin_m: float = 0.5
    ignore_followers: bool = True
    follower_corridor_m: float = 1.5

    w_safety: float = 3.0
    w_anchor: float = 1.0
    w_smooth: float = 1.0
    w_progress: float = 0.3
    progress_target: Literal["plan", "speed_limit"] = "plan"
    w_accel: float = 0.3
    accel_reference: Literal["zero", "plan"] = "zero"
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
            raise ValueError(f"motion_guidance must be 'full', 'most_likely' or 'none', got {self.motion_guidance!r}")
        if self.mode_weighting not in ("probability", "paper"):
            raise ValueError(f"mode_weighting must be 'probability' or 'paper', got {self.mode_weighting!r}")
        if self.implicit_grad not in ("gauss_newton", "exact", "none"):
            raise ValueError(f"bad implicit_grad {self.implicit_grad!r}")
        if self.solver_backend not in ("auto", "torch", "compiled"):
            raise ValueError(f"solver_backend must be 'auto', 'torch' or 'compiled', got {self.solver_backend!r}")
        if self.solver_backend == "compiled" and self.problem != "motion":
            raise ValueError("solver_backend='compiled' implements the motion problem only")
        if self.accel_reference not in ("zero", "plan"):
            raise ValueError(f"accel_reference must be 'zero' or 'plan', got {self.accel_reference!r}")
        if self.progress_target not in ("plan", "speed_limit"):
            raise ValueError(f"progress_target must be 'plan' or 'speed_limit', got {self.progress_target!r}")
        if self.dt <= 0 or self.wheelbase <= 0:
            raise ValueError("dt and wheelbase must be positive")
        if self.sigma_occupancy <= 0 or self.sigma_motion <= 0:
            raise ValueError("field sigmas must be positive")
        if not self.min_accel < 0 < self.max_accel or self.max_steer <= 0:
            raise ValueError("need min_accel < 0 < max_accel and max_steer > 0")
        if self.max_iterations < 0 or self.occupancy_max_cells < 0:
            raise ValueError("max_iterations and occupancy_max_cells must be >= 0")
        if self.footprint_circles < 1 or self.ego_length <= 0 or self.ego_width <= 0:
            raise ValueError("need footprint_circles >= 1 and a positive ego size")
        if not 0 < self.sigma_motion_min <= self.sigma_motion_max:
            raise ValueError("need 0 < sigma_motion_min <= sigma_motion_max")

    def solver_kwargs(self, **changes) -> dict:
        """The Levenberg-Marquardt settings as the solvers' keyword arguments
        (:func:`hpp.refine.solver.levenberg_marquardt_normal`,
        :func:`hpp.refine.compiled.solve_motion`), with ``changes`` replacing some."""
        kwargs = dict(
            max_iterations=self.max_iterations,
            tolerance=self.tolerance,
            damping_init=self.damping_init,
            damping_min=self.damping_min,
            damping_max=self.damping_max,
            damping_up=self.damping_up,
            damping_down=self.damping_down,
        )
        kwargs.update(changes)
        return kwargs

    def weight(self, name: str) -> float:
        """The configured value of weight ``name`` (one of :data:`WEIGHT_NAMES`)."""
        return float(getattr(self, f"w_{name}"))

    def with_(self, **changes) -> "RefineConfig":
        return replace(self, **changes)

    def for_guidance(self, guidance: str) -> "RefineConfig":
        """This config with one of :data:`GUIDANCE` (``hpp eval --guidance``): ``"both"`` =
        occupancy + every mode (the paper's HPP, Table 11 row 0), ``"occupancy_most_likely"``
        (occupancy + each agent's most likely mode, row 6), ``"occupancy"`` (row 5),
        ``"modes"`` (full motion, row 4), ``"most_likely"`` (row 3), ``"none"`` (rows 1-2)."""
        if guidance not in GUIDANCE:
            raise ValueError(f"guidance must be one of {GUIDANCE}, got {guidance!r}")
        occupancy, motion = GUIDANCE[guidance]
        return replace(self, use_occupancy=occupancy, motion_guidance=motion)

    def for_model(self, model_cfg) -> "RefineConfig":
        """This config with the guidance switches of a :class:`hpp.model.config.ModelConfig`
        (Table 11's ``guide_occupancy`` / ``guide_motion``)."""
        return replace(self, use_occupancy=bool(model_cfg.guide_occupancy), motion_guidance=model_cfg.guide_motion)


#: Named guidance settings -> (use_occupancy, motion_guidance): Table 11's rows at inference
#: (row 0 both, 6 occupancy_most_likely, 5 occupancy, 4 modes, 3 most_likely, 1-2 none).
GUIDANCE = {
    "both": (True, "full"),
    "occupancy_most_likely": (True, "most_likely"),
    "occupancy": (True, "none"),
    "modes": (False, "full"),
    "most_likely": (False, "most_likely"),
    "none": (False, "none"),
}

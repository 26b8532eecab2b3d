"""Hybrid-prediction-guided refinement (paper Sec. III-F): cost profiles, Frenet frame,
kinematic bicycle MPC and a batched differentiable Levenberg-Marquardt solver."""

from hpp.refine.config import GUIDANCE, WEIGHT_NAMES, RefineConfig
from hpp.refine.context import GridGeometry, RefineContext
from hpp.refine.frenet import FrenetFrame, FrenetProjection
from hpp.refine.refine import RefineCounter, RefineResult, refine_batch, refine_plan
from hpp.refine.solver import SolverResult, levenberg_marquardt, levenberg_marquardt_normal

__all__ = [
    "GUIDANCE",
    "WEIGHT_NAMES",
    "RefineConfig",
    "RefineContext",
    "FrenetFrame",
    "FrenetProjection",
    "GridGeometry",
    "RefineCounter",
    "RefineResult",
    "refine_batch",
    "refine_plan",
    "SolverResult",
    "levenberg_marquardt",
    "levenberg_marquardt_normal",
]

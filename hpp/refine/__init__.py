"""Hybrid-prediction-guided refinement (paper Sec. III-F): cost profiles, Frenet frame,
kinematic bicycle MPC and a batched differentiable Levenberg-Marquardt solver."""
from hpp.refine.config import WEIGHT_NAMES, RefineConfig
from hpp.refine.frenet import FrenetFrame, FrenetProjection
from hpp.refine.refine import (GridGeometry, RefineCounter, RefineResult, refine_batch,
                               refine_plan)
from hpp.refine.solver import SolverResult, levenberg_marquardt, levenberg_marquardt_normal

__all__ = ["WEIGHT_NAMES", "RefineConfig", "FrenetFrame", "FrenetProjection", "GridGeometry",
           "RefineCounter", "RefineResult", "refine_batch", "refine_plan", "SolverResult",
           "levenberg_marquardt", "levenberg_marquardt_normal"]

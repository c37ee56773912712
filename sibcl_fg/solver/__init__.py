"""sibcl_fg.solver: the batched Levenberg-Marquardt pose refinement (RPRB) and robust costs."""

from sibcl_fg.solver.lm import (
    FactoredJacobian,
    LevelEval,
    LevelInput,
    LevelSystem,
    LMSolver,
    SolverConfig,
    SolverResult,
    bilinear_sample,
    build_system,
    damping_lambda,
    hessian_covariance,
    level_scale,
    lm_step,
    residuals,
)
from sibcl_fg.solver.robust import ROBUST_COSTS, barron, cauchy, get_robust_cost, huber

__all__ = [
    "ROBUST_COSTS",
    "FactoredJacobian",
    "LMSolver",
    "LevelEval",
    "LevelInput",
    "LevelSystem",
    "SolverConfig",
    "SolverResult",
    "barron",
    "bilinear_sample",
    "build_system",
    "cauchy",
    "damping_lambda",
    "get_robust_cost",
    "hessian_covariance",
    "huber",
    "level_scale",
    "lm_step",
    "residuals",
]

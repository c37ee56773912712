"""sibcl_fg.fusion: GTSAM fusion of odometry and satellite fixes (the only gtsam importer)."""

from .batch import BatchResult, smooth_batch, solve_batch
from .config import FallbackConfig, FixConfig, FusionConfig, HypothesisConfig, OdomNoiseConfig
from .noise import (
    body_to_world_cov,
    fit_cov_scale,
    fix_covariance,
    nees,
    odom_step_covariance,
    world_to_body_cov,
)
from .online import FixDecision, OnlineSmoother, smooth_online

__all__ = [
    "BatchResult",
    "FallbackConfig",
    "HypothesisConfig",
    "solve_batch",
    "FixConfig",
    "FixDecision",
    "FusionConfig",
    "OdomNoiseConfig",
    "OnlineSmoother",
    "body_to_world_cov",
    "fit_cov_scale",
    "fix_covariance",
    "nees",
    "odom_step_covariance",
    "smooth_batch",
    "smooth_online",
    "world_to_body_cov",
]

"""sibcl_fg.fusion: GTSAM fusion of odometry and satellite fixes (the only gtsam importer)."""

from .config import FixConfig, FusionConfig, OdomNoiseConfig
from .noise import (
    body_to_world_cov,
    fit_cov_scale,
    fix_covariance,
    nees,
    odom_step_covariance,
    world_to_body_cov,
)
from .smoother import FixDecision, OnlineSmoother, smooth_batch, smooth_online

__all__ = [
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

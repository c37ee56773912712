"""Simulated drives for the fusion tests and benchmark: ground truth, drifting odometry, fixes.

All numpy and seeded. Poses are (east_m, north_m, yaw_rad); odometry increments are in the
body frame of the earlier pose; fix errors are drawn in the vehicle's axes (lateral positive to
the right of the heading, longitudinal along it) as the project's metric defines them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sibcl_fg.geometry.map_pose import position_error, yaw_error

from .noise import body_to_world_cov
from .se2 import between, dead_reckon, expmap, wrap_rad


@dataclass
class FixErrorModel:
    """Gaussian fix errors in the vehicle's axes plus gross outliers."""

    sigma_lat_m: float = 0.3  # m, lateral sigma
    sigma_lon_m: float = 0.3  # m, longitudinal sigma
    sigma_yaw_deg: float = 1.0  # deg, yaw sigma
    outlier_frac: float = 0.0  # fraction of fixes with a gross error
    outlier_min_m: float = 5.0  # m, smallest gross position error
    outlier_max_m: float = 30.0  # m, largest gross position error
    outlier_yaw_deg: float = 20.0  # deg, gross yaw errors are uniform in +- this


@dataclass
class OdomDriftModel:
    """KISS-ICP-like odometry drift: a scale error, a yaw bias per metre, white noise."""

    scale_error: float = 0.005  # unitless, relative translation error (0.005 = 0.5 %)
    yaw_bias_deg_per_m: float = 0.002  # deg per m travelled, constant yaw drift
    sigma_xy_m: float = 0.005  # m, white noise per step
    sigma_yaw_deg: float = 0.01  # deg, white noise per step


def curvy_path(
    n_frames: int, dt_s: float = 0.1, speed_mps: float = 8.0, seed: int = 0
) -> np.ndarray:
    """Ground-truth poses (N, 3) of a smooth drive: constant speed, yaw rate a sum of random
    sinusoids (up to ~0.3 rad/s), starting at the origin heading east."""
    rng = np.random.default_rng(seed)
    t_s = np.arange(n_frames - 1) * dt_s
    amp = rng.uniform(0.05, 0.15, 3)  # rad/s
    period_s = rng.uniform(8.0, 40.0, 3)
    phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    yaw_rate = (amp * np.sin(2.0 * np.pi * t_s[:, None] / period_s + phase)).sum(-1)
    twist = np.stack([np.full_like(t_s, speed_mps * dt_s), np.zeros_like(t_s), yaw_rate * dt_s], -1)
    return dead_reckon(np.zeros(3), expmap(twist))


def drift_odometry(T_gt: np.ndarray, model: OdomDriftModel, rng: np.random.Generator) -> np.ndarray:
    """Odometry increments (N-1, 3) from ground truth (N, 3) with scale error, yaw bias and
    white noise."""
    d = between(T_gt[:-1], T_gt[1:])
    dist_m = np.hypot(d[:, 0], d[:, 1])
    odom = d.copy()
    odom[:, :2] *= 1.0 + model.scale_error
    odom[:, :2] += rng.normal(0.0, model.sigma_xy_m, (len(d), 2))
    odom[:, 2] += np.radians(model.yaw_bias_deg_per_m * dist_m)
    odom[:, 2] += rng.normal(0.0, np.radians(model.sigma_yaw_deg), len(d))
    return odom


def lat_lon_to_world(d_lat_m: np.ndarray, d_lon_m: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(east, north) offsets (N, 2) of lateral (right) / longitudinal (forward) offsets."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack([d_lat_m * s + d_lon_m * c, -d_lat_m * c + d_lon_m * s], -1)


def lat_lon_cov_to_world(cov_lly: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Covariances (N, 3, 3) over (lateral_m, longitudinal_m, yaw_rad) -> world (east, north,
    yaw). Lateral is -y of the body, longitudinal +x."""
    P = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # (lat, lon, yaw) -> body
    return body_to_world_cov(P @ cov_lly @ P.T, yaw_rad)


def draw_fixes(
    T_gt: np.ndarray, model: FixErrorModel, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixes (N, 3), their reported world covariances (N, 3, 3) (the inlier model, also for the
    outliers: a solver is over-confident exactly there) and the outlier mask (N,)."""
    n = len(T_gt)
    yaw = T_gt[:, 2]
    d_lat = rng.normal(0.0, model.sigma_lat_m, n)
    d_lon = rng.normal(0.0, model.sigma_lon_m, n)
    d_yaw = rng.normal(0.0, np.radians(model.sigma_yaw_deg), n)
    outlier = rng.random(n) < model.outlier_frac
    r_m = rng.uniform(model.outlier_min_m, model.outlier_max_m, n)
    ang = rng.uniform(0.0, 2.0 * np.pi, n)
    d_lat = np.where(outlier, r_m * np.cos(ang), d_lat)
    d_lon = np.where(outlier, r_m * np.sin(ang), d_lon)
    gross_yaw = rng.uniform(-1.0, 1.0, n) * np.radians(model.outlier_yaw_deg)
    d_yaw = np.where(outlier, gross_yaw, d_yaw)
    fix = T_gt.copy()
    fix[:, :2] += lat_lon_to_world(d_lat, d_lon, yaw)
    fix[:, 2] = wrap_rad(yaw + d_yaw)
    cov_lly = np.diag(
        [model.sigma_lat_m**2, model.sigma_lon_m**2, np.radians(model.sigma_yaw_deg) ** 2]
    )
    cov = lat_lon_cov_to_world(np.broadcast_to(cov_lly, (n, 3, 3)), fix[:, 2])
    return fix, cov, outlier


def position_errors_m(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """Euclidean position errors (N,) in m (:func:`sibcl_fg.geometry.map_pose.position_error`)."""
    return position_error(np.asarray(T_est), np.asarray(T_gt))


def yaw_errors_rad(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """Wrapped yaw errors (N,) in rad (:func:`sibcl_fg.geometry.map_pose.yaw_error`)."""
    return yaw_error(np.asarray(T_est), np.asarray(T_gt))

"""Noise models of the fusion back end, in numpy: odometry steps, satellite fixes, NEES.

Covariance frames: "world" covariances are over (east_m, north_m, yaw_rad) perturbations
added to the pose; "body" covariances are over gtsam's Pose2 tangent (v_x forward, v_y left,
omega) with right perturbations ``X = X_hat * Exp(xi)``, which is what gtsam's noise models
and ``marginalCovariance`` use. To first order the two differ by the rotation of the position
block by the heading: ``C_world = J C_body J^T`` with ``J = diag(R(yaw), 1)``.
"""

from __future__ import annotations

import math

import numpy as np

from .config import FixConfig, OdomNoiseConfig
from .se2 import adjoint, inverse, wrap_rad

CHI2_3_MEDIAN = 2.365973884375338  # median of chi2 with 3 degrees of freedom


def chi2_3_cdf(x: float) -> float:
    """CDF of chi2 with 3 dof: erf(sqrt(x/2)) - sqrt(2x/pi) exp(-x/2) (no scipy needed)."""
    if x <= 0.0:
        return 0.0
    return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)


def chi2_3_ppf(q: float) -> float:
    """Quantile of chi2 with 3 dof, by bisection on :func:`chi2_3_cdf`."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {q}")
    lo, hi = 0.0, 1.0
    while chi2_3_cdf(hi) < q:
        hi *= 2.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if chi2_3_cdf(mid) < q else (lo, mid)
    return 0.5 * (lo + hi)


def odom_step_covariance(
    delta: np.ndarray, cfg: OdomNoiseConfig, step_index: np.ndarray | int | None = None
) -> np.ndarray:
    """Diagonal covariance (..., 3, 3) (m^2, m^2, rad^2) of odometry steps (..., 3).

    ``delta`` = (dx_m, dy_m, dyaw_rad) in the body frame of the earlier pose. Sigmas are a
    constant part plus parts proportional to the distance travelled and the angle turned;
    steps whose index in the drive (``step_index``, broadcast with ``delta[..., 0]``; step k
    goes from frame k to k + 1; None: no startup) is below ``cfg.startup_steps`` get
    ``cfg.startup_sigma_xy_m`` more (the odometry's first steps).
    """
    delta = np.asarray(delta, dtype=float)
    if delta.shape[-1:] != (3,):
        raise ValueError(f"delta must have shape (..., 3), got {delta.shape}")
    dist_m = np.hypot(delta[..., 0], delta[..., 1])
    turn_deg = np.degrees(np.abs(delta[..., 2]))
    sigma_xy_m = cfg.sigma_xy_m + cfg.sigma_xy_per_m * dist_m
    if step_index is not None and cfg.startup_steps > 0:
        startup = np.asarray(step_index) < cfg.startup_steps
        sigma_xy_m = sigma_xy_m + np.where(startup, cfg.startup_sigma_xy_m, 0.0)
    sigma_yaw_rad = np.radians(
        cfg.sigma_yaw_deg + cfg.sigma_yaw_per_deg * turn_deg + cfg.sigma_yaw_per_m * dist_m
    )
    cov = np.zeros((*delta.shape[:-1], 3, 3))
    cov[..., 0, 0] = cov[..., 1, 1] = sigma_xy_m**2
    cov[..., 2, 2] = sigma_yaw_rad**2
    return cov


def cv_step_covariance(cfg: OdomNoiseConfig) -> np.ndarray:
    """Diagonal covariance (3, 3) of a constant-velocity bridge of a missing odometry step."""
    sigma_yaw_rad = math.radians(cfg.cv_sigma_yaw_deg)
    return np.diag([cfg.cv_sigma_xy_m**2, cfg.cv_sigma_xy_m**2, sigma_yaw_rad**2])


def step_to_factor_cov(delta: np.ndarray, cov_step: np.ndarray) -> np.ndarray:
    """Covariance of an odometry step in the earlier pose's frame -> the tangent of
    ``gtsam.BetweenFactorPose2`` (its error is Logmap(measured^-1 * x1^-1 * x2), at the later
    pose): ``Ad(delta^-1) C Ad(delta^-1)^T``."""
    Ad = adjoint(inverse(delta))
    return Ad @ cov_step @ np.swapaxes(Ad, -1, -2)


def _rotation_jacobian(yaw_rad: np.ndarray) -> np.ndarray:
    """J (..., 3, 3) = diag(R(yaw), 1): body tangent -> world (east, north, yaw) perturbation."""
    yaw_rad = np.asarray(yaw_rad, dtype=float)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    J = np.zeros((*yaw_rad.shape, 3, 3))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = c, -s, s, c
    J[..., 2, 2] = 1.0
    return J


def world_to_body_cov(cov_world: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(..., 3, 3) covariance over (east, north, yaw) -> gtsam Pose2 tangent (x fwd, y left,
    theta) at heading ``yaw_rad`` (...): ``J^T C J``."""
    J = _rotation_jacobian(yaw_rad)
    return np.swapaxes(J, -1, -2) @ np.asarray(cov_world, dtype=float) @ J


def body_to_world_cov(cov_body: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Inverse of :func:`world_to_body_cov`: ``J C J^T``."""
    J = _rotation_jacobian(yaw_rad)
    return J @ np.asarray(cov_body, dtype=float) @ np.swapaxes(J, -1, -2)


def position_sigma_m(cov: np.ndarray) -> np.ndarray:
    """Largest position sigma (...) (m): sqrt of the top eigenvalue of the 2x2 position block
    (rotation invariant, so world or body covariances give the same). NaN if not finite."""
    P = np.asarray(cov, dtype=float)[..., :2, :2]
    finite = np.isfinite(P).all((-1, -2))
    P = np.where(finite[..., None, None], P, 0.0)
    tr, det = P[..., 0, 0] + P[..., 1, 1], P[..., 0, 0] * P[..., 1, 1] - P[..., 0, 1] * P[..., 1, 0]
    top = 0.5 * tr + np.sqrt(np.maximum(0.25 * tr**2 - det, 0.0))
    return np.where(finite, np.sqrt(np.maximum(top, 0.0)), np.nan)


def floor_position_cov(cov: np.ndarray, min_sigma_m: float) -> np.ndarray:
    """Copy of covariances (..., 3, 3) whose position block has its eigenvalues floored at
    ``min_sigma_m**2`` (the eigenvectors kept; raising a block in the Loewner order)."""
    out = np.array(cov, dtype=float)
    w, V = np.linalg.eigh(out[..., :2, :2])
    w = np.maximum(w, min_sigma_m**2)
    out[..., :2, :2] = (V * w[..., None, :]) @ np.swapaxes(V, -1, -2)
    return out


def fix_covariance(cov_solver_world: np.ndarray, cfg: FixConfig) -> np.ndarray:
    """Covariance (..., 3, 3) (world) a fix enters the graph with.

    Scaled by ``cfg.cov_scale``; the eigenvalues of the position block are floored at
    ``min_sigma_m**2`` and the yaw variance at ``min_sigma_yaw_deg**2`` (in rad^2). The
    position-yaw cross terms are kept: raising the diagonal blocks in the Loewner order keeps a
    PSD matrix PSD; if the input was not PSD they are dropped. Non-finite inputs stay as they
    are (non-finite), so that callers can reject them.
    """
    C = np.asarray(cov_solver_world, dtype=float) * cfg.cov_scale
    if C.shape[-2:] != (3, 3):
        raise ValueError(f"cov_solver_world must have shape (..., 3, 3), got {C.shape}")
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    finite = np.isfinite(C).all((-1, -2))
    out = floor_position_cov(np.where(finite[..., None, None], C, np.eye(3)), cfg.min_sigma_m)
    out[..., 2, 2] = np.maximum(out[..., 2, 2], math.radians(cfg.min_sigma_yaw_deg) ** 2)
    not_psd = np.linalg.eigvalsh(out)[..., 0] <= 0.0
    out[..., :2, 2] = np.where(not_psd[..., None], 0.0, out[..., :2, 2])
    out[..., 2, :2] = np.where(not_psd[..., None], 0.0, out[..., 2, :2])
    return np.where(finite[..., None, None], out, C)


def nees(err_world: np.ndarray, cov_world: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e^T C^-1 e`` (N,) of errors (N, 3) (east_m,
    north_m, yaw_rad; yaw is wrapped here) under covariances (N, 3, 3); NaN where a covariance
    is not finite or not positive definite, or the error is not finite."""
    e = np.asarray(err_world, dtype=float).copy()
    C = np.asarray(cov_world, dtype=float)
    if e.shape[-1:] != (3,) or C.shape != (*e.shape, 3):
        raise ValueError(
            f"nees: err_world must be (N, 3) and cov_world (N, 3, 3), got {e.shape}, {C.shape}"
        )
    e[..., 2] = wrap_rad(e[..., 2])
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    ok = np.isfinite(C).all((-1, -2)) & np.isfinite(e).all(-1)
    C = np.where(ok[..., None, None], C, np.eye(3))
    w = np.linalg.eigvalsh(C)
    ok &= w[..., 0] > 1e-12 * np.maximum(np.abs(w[..., -1]), 1e-300)
    C = np.where(ok[..., None, None], C, np.eye(3))
    e0 = np.where(ok[..., None], e, 0.0)
    d2 = np.einsum("...i,...i->...", e0, np.linalg.solve(C, e0[..., None])[..., 0])
    return np.where(ok, d2, np.nan)


def fit_cov_scale(
    err_world: np.ndarray,
    cov_world: np.ndarray,
    quantile: float = 0.5,
    gate_prob: float = 0.999,
    iterations: int = 20,
) -> float:
    """Covariance scale ``s`` so that the errors look chi2(3)-distributed under ``s * C``.

    Starts from ``quantile(NEES) / chi2_3_ppf(quantile)`` (the median: 2.366), then iterates on
    the inliers ``NEES / s <= chi2_3_ppf(gate_prob)``, matching their quantile to the quantile of
    the chi2(3) truncated at that gate, so that gross outliers do not bias the scale (a plain
    median with 20 % outliers would read the 62.5 % inlier quantile, ~1.3x too large).
    """
    for name, q in (("quantile", quantile), ("gate_prob", gate_prob)):
        if not 0.0 < q < 1.0:
            raise ValueError(f"fit_cov_scale: {name} must be in (0, 1), got {q}")
    if iterations < 0:
        raise ValueError(f"fit_cov_scale: iterations must be >= 0, got {iterations}")
    d2 = nees(err_world, cov_world)
    n = d2.size
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        raise ValueError(
            f"fit_cov_scale: no finite NEES among {n} error / covariance pairs (an error not "
            "finite, or a covariance not finite or not positive definite)"
        )
    scale = float(np.quantile(d2, quantile)) / chi2_3_ppf(quantile)
    gate = chi2_3_ppf(gate_prob)
    q_truncated = chi2_3_ppf(quantile * gate_prob)  # the quantile within [0, gate]
    for _ in range(iterations):
        inliers = d2[d2 <= gate * scale]
        if inliers.size == 0:
            break
        new = float(np.quantile(inliers, quantile)) / q_truncated
        if abs(new - scale) <= 1e-9 * scale:
            scale = new
            break
        scale = new
    return scale

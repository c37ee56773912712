"""Shared pieces of the fusion graphs: input checks, gtsam conversions, noise models, bridges.

Poses are (east_m, north_m, yaw_rad) arrays; gtsam's ``Pose2`` noise models are over the body
tangent (see :mod:`sibcl_fg.fusion.noise`). Only built-in factors are used (a
``gtsam.CustomFactor`` is ~70x slower inside the optimisers).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from .config import ROBUST_KERNELS, FixConfig
from .se2 import scale_twist


def as_array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` (None = any length), else a ValueError."""
    arr = np.asarray(value, dtype=float)
    ok = arr.ndim == len(shape) and all(
        s is None or s == a for s, a in zip(shape, arr.shape, strict=True)
    )
    if not ok:
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    return arr


def pose2(T: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(T[0]), float(T[1]), float(T[2]))


def pose2_array(pose: gtsam.Pose2) -> np.ndarray:
    return np.array([pose.x(), pose.y(), pose.theta()])


def gaussian(cov_body: np.ndarray) -> gtsam.noiseModel.Gaussian:
    return gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(cov_body, dtype=float))


def check_robust(cfg: FixConfig) -> None:
    """Both kernels of ``cfg`` known (a config changed after its checks; ``fix_noise`` would
    take an unknown name for none)."""
    for key, value in (("robust", cfg.robust), ("batch_robust", cfg.batch_robust or "none")):
        if value not in ROBUST_KERNELS:
            raise ValueError(f"fix.{key} must be one of {ROBUST_KERNELS}, got {value!r}")


def fix_noise(
    cov_body: np.ndarray, cfg: FixConfig, robust: str | None = None, inflation: float = 1.0
) -> gtsam.noiseModel.Base:
    """Gaussian noise of a fix, its covariance ``cov_body`` times ``inflation``, wrapped in the
    M-estimator ``robust`` (default: the configured ``cfg.robust``) of width ``cfg.robust_k``
    in the fix's own sigmas (those of ``cov_body``): the inflation for errors shared by
    neighbouring fixes weighs a fix less, it does not make a 3-sigma outlier an inlier."""
    base = gaussian(cov_body * inflation)
    robust = robust or cfg.robust
    k = cfg.robust_k / math.sqrt(inflation)
    if robust == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    elif robust == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(k)
    elif robust == "gm":
        kernel = gtsam.noiseModel.mEstimator.GemanMcClure.Create(k)
    else:
        return base
    return gtsam.noiseModel.Robust.Create(kernel, base)


def bridge_deltas(deltas: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill missing odometry steps (rows with a NaN) with the constant-velocity bridge.

    Each missing row k takes the last valid row j < k, its twist scaled by dt_s[k] / dt_s[j]
    (ratio 1 if either dt is not a positive finite number), or zero motion if there is none.
    Returns the filled deltas (N-1, 3) and the mask of bridged rows (N-1,).
    """
    deltas = np.asarray(deltas, dtype=float)
    dt_s = np.asarray(dt_s, dtype=float)
    valid = np.isfinite(deltas).all(-1)
    idx = np.where(valid, np.arange(len(deltas)), -1)
    last = np.maximum.accumulate(idx)  # last valid row at or before k
    bridged = ~valid
    has_last = last >= 0
    src = np.where(has_last, last, 0)
    dt_last = dt_s[src]
    ok_dt = np.isfinite(dt_s) & (dt_s > 0) & np.isfinite(dt_last) & (dt_last > 0)
    ratio = np.where(ok_dt, dt_s / np.where(ok_dt, dt_last, 1.0), 1.0)
    source = np.where(has_last[:, None], deltas[src], 0.0)
    filled = np.where(bridged[:, None], scale_twist(np.nan_to_num(source), ratio), deltas)
    return filled, bridged


def cv_bridge(last_delta: np.ndarray | None, last_dt_s: float, dt_s: float) -> np.ndarray:
    """One constant-velocity bridge (3,), the same rule as :func:`bridge_deltas`."""
    if last_delta is None:
        return np.zeros(3)
    ok = all(math.isfinite(t) and t > 0 for t in (last_dt_s, dt_s))
    return scale_twist(last_delta, dt_s / last_dt_s if ok else 1.0)


def check_drive(
    prior_pose: np.ndarray,
    prior_cov_world: np.ndarray,
    deltas: np.ndarray,
    dt_s: np.ndarray,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Validate the arrays of a drive of N frames; ValueError naming the argument."""
    fix_pose = as_array("fix_pose", fix_pose, (None, 3))
    n = len(fix_pose)
    if n < 2:
        raise ValueError(f"a drive needs at least 2 frames, got {n}")
    return (
        as_array("prior_pose", prior_pose, (3,)),
        as_array("prior_cov_world", prior_cov_world, (3, 3)),
        as_array("deltas", deltas, (n - 1, 3)),
        as_array("dt_s", dt_s, (n - 1,)),
        fix_pose,
        as_array("fix_cov_world", fix_cov_world, (n, 3, 3)),
    )


def bool_array(name: str, value: np.ndarray, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr.astype(bool)

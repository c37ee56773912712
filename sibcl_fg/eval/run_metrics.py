"""Errors of a sequential run against the truth: what ``summary.json`` of ``sibcl-fg smooth``
reports and what ``sibcl-fg calibrate`` fits.

* :func:`planar_errors`: lateral / longitudinal m and yaw deg of planar IMU poses in the
  truth's axes (:func:`sibcl_fg.geometry.map_pose.pose_errors`);
* :func:`trajectory_metrics`: per-axis error statistics, ATE (position RMSE) and drift (m per
  100 m travelled) of a drive (:mod:`sibcl_fg.eval.trajectory`: ``position_errors``, ``ate``,
  ``drift_line``);
* :func:`outage_report`: the error inside and after each simulated fix outage;
* :func:`fix_errors_and_covariances`: world errors and solver covariances of the fixes of a
  ``frames.csv`` (:mod:`sibcl_fg.eval.frames_csv`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from sibcl_fg.eval.trajectory import ate, distance_travelled, drift_line, position_errors
from sibcl_fg.geometry.map_pose import pose_errors, yaw_error


def planar_errors(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, 3) lateral m, longitudinal m, yaw deg of IMU poses (truth's axes)."""
    e = pose_errors(np.asarray(est, np.float64), np.asarray(gt, np.float64))
    return np.stack([e["lateral"], e["longitudinal"], e["yaw_deg"]], -1)


def error_stats(a: np.ndarray) -> dict[str, float | None]:
    """Median, 95th percentile, mean and maximum of ``|a|`` over its finite values (None
    each when there is none)."""
    a = np.abs(np.asarray(a, np.float64))
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"median": None, "p95": None, "mean": None, "max": None}
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "mean": float(a.mean()),
        "max": float(a.max()),
    }


def trajectory_metrics(est: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """Per-axis error stats, ATE (position RMSE) and drift (slope of the position error
    against the distance travelled, m per 100 m) of IMU poses (N, 3) against the truth."""
    est_xy, gt_xy = np.asarray(est)[:, :2], np.asarray(gt)[:, :2]
    err = planar_errors(est, gt)
    pos = position_errors(gt_xy, est_xy)
    dist = distance_travelled(gt_xy)
    ok = np.isfinite(pos)
    return {
        "n_frames": len(gt),
        "length_m": float(dist[-1]) if len(dist) else 0.0,
        "lateral_m": error_stats(err[:, 0]),
        "longitudinal_m": error_stats(err[:, 1]),
        "yaw_deg": error_stats(err[:, 2]),
        "position_m": error_stats(pos),
        "ate_rmse_m": ate(gt_xy[ok], est_xy[ok])["rmse_m"] if ok.any() else None,
        "drift_m_per_100m": drift_line(dist[ok], pos[ok])[0],
    }


def outage_report(
    timestamps: np.ndarray, est: np.ndarray, gt: np.ndarray, outages: Sequence[Sequence[float]]
) -> list[dict[str, Any]]:
    """Per simulated outage ``[t0, t1]`` (s after the first frame): the largest position
    error inside it, the error when fixes return, and the recovery time: seconds after the
    outage until the error is back within max(1.5 x the median error before the outage, 0.5 m)
    (None if it never is)."""
    t = np.asarray(timestamps, np.float64)
    t = t - t[0]
    pos = position_errors(gt[:, :2], est[:, :2])
    out = []
    for t0, t1 in outages:
        inside = (t >= t0) & (t < t1)
        before, after = t < t0, t >= t1
        ref = max(1.5 * float(np.median(pos[before])) if before.any() else 0.0, 0.5)
        rec = None
        if after.any():
            ok = np.flatnonzero(after & (pos <= ref))
            rec = float(t[ok[0]] - t1) if ok.size else None
        out.append({
            "from_s": t0, "to_s": t1, "frames": int(inside.sum()),
            "max_error_m": float(pos[inside].max()) if inside.any() else None,
            "error_at_return_m": float(pos[after][0]) if after.any() else None,
            "recovered_within_m": ref, "recovery_s": rec,
        })  # fmt: skip
    return out


def fix_errors_and_covariances(cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """World errors (N, 3) (east_m, north_m, yaw_rad) and solver covariances (N, 3, 3) of the
    fixes of a frames.csv (rows without a fix are NaN)."""
    fix = np.stack([cols["fix_east_m"], cols["fix_north_m"], np.radians(cols["fix_yaw_deg"])], -1)
    gt = np.stack([cols["gt_east_m"], cols["gt_north_m"], np.radians(cols["gt_yaw_deg"])], -1)
    err = np.concatenate([fix[:, :2] - gt[:, :2], yaw_error(fix, gt)[:, None]], -1)
    c = cols
    cov = np.stack([
        np.stack([c["fix_cov_ee"], c["fix_cov_en"], c["fix_cov_ey"]], -1),
        np.stack([c["fix_cov_en"], c["fix_cov_nn"], c["fix_cov_ny"]], -1),
        np.stack([c["fix_cov_ey"], c["fix_cov_ny"], c["fix_cov_yy"]], -1),
    ], -2)  # fmt: skip
    return err, cov


__all__ = [
    "error_stats",
    "fix_errors_and_covariances",
    "outage_report",
    "planar_errors",
    "trajectory_metrics",
]

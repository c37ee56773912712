"""The ``frames.csv`` schema of a ``sibcl-fg smooth`` run: its columns and its reader.

One row per processed frame of the drive: the truth, the prior of the refinement, the SIBCL
fix (pose, solver covariance, status), the estimate and its covariance, the errors of each
(lateral / longitudinal m, yaw deg in the truth's axes) and the online estimate of an offline
run. Positions are (east, north) m in the drive's local metric frame, whose origin is in the
run's ``summary.json``. The writer is :mod:`sibcl_fg.sequential.records`; readers (the run
reports of :mod:`sibcl_fg.eval.runs`, ``sibcl-fg calibrate``) use :func:`read_frames_csv`.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError

FRAMES_COLUMNS = (
    "frame", "index", "timestamp", "dist_m",
    "gt_east_m", "gt_north_m", "gt_yaw_deg",
    "prior_east_m", "prior_north_m", "prior_yaw_deg",
    "fix_east_m", "fix_north_m", "fix_yaw_deg", "fix_sigma_east_m", "fix_sigma_north_m",
    "fix_sigma_yaw_deg", "fix_status", "fix_mahalanobis2",
    "fix_cov_ee", "fix_cov_en", "fix_cov_ey", "fix_cov_nn", "fix_cov_ny", "fix_cov_yy",
    "est_east_m", "est_north_m", "est_yaw_deg",
    "cov_ee", "cov_en", "cov_nn", "cov_yy",
    "err_lateral_m", "err_longitudinal_m", "err_yaw_deg",
    "prior_err_lateral_m", "prior_err_longitudinal_m", "prior_err_yaw_deg",
    "fix_err_lateral_m", "fix_err_longitudinal_m", "fix_err_yaw_deg",
    "online_east_m", "online_north_m", "online_yaw_deg",
    "online_err_lateral_m", "online_err_longitudinal_m", "online_err_yaw_deg",
    "fix_outlier",
)  # fmt: skip
"""Columns of ``frames.csv`` (local metric frame of the drive; ``summary.json`` has its origin)."""

TEXT_COLUMNS = ("frame", "fix_status")
"""The columns read as strings; every other one is a number (an empty cell reads as NaN)."""


def read_frames_csv(path: str | Path) -> dict[str, np.ndarray]:
    """``frames.csv`` of a run as columns (floats; ``frame`` and ``fix_status`` as strings)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err})") from err
    if not rows:
        raise DataError(f"{path}: no frames")
    missing = [c for c in FRAMES_COLUMNS if c not in rows[0]]
    if missing:
        raise DataError(f"{path}: not a frames.csv of sibcl-fg smooth (missing {missing[:4]})")
    out: dict[str, np.ndarray] = {}
    for c in FRAMES_COLUMNS:
        vals = [r[c] for r in rows]
        if c in TEXT_COLUMNS:
            out[c] = np.asarray(vals)
        else:
            out[c] = np.asarray([float(v) if v != "" else np.nan for v in vals], np.float64)
    return out


__all__ = ["FRAMES_COLUMNS", "TEXT_COLUMNS", "read_frames_csv"]

"""``sibcl-fg calibrate``: the covariance scale of the SIBCL fixes fitted on saved runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.frames_csv import read_frames_csv
from sibcl_fg.eval.run_metrics import fix_errors_and_covariances
from sibcl_fg.fusion.calibration import fit_fix_calibration
from sibcl_fg.io import refuse_incomplete

MIN_FIXES = 10
"""The fewest fixes a calibration is fitted on."""


def calibrate_fixes(run_dirs: list[str | Path]) -> dict[str, Any]:
    """Fit the covariance scale of the SIBCL fixes on runs (``frames.csv``, best of mode
    ``single`` on validation drives) so that the fixes are statistically consistent: returns
    ``{"cov_scale", "n_fixes", "nees_median_raw", "nees_median_scaled", "nees_mean_inliers",
    "inlier_fraction", "runs"}`` (:func:`~sibcl_fg.fusion.calibration.fit_fix_calibration`)."""
    errs, covs = [], []
    for d in run_dirs:
        refuse_incomplete(d)
        e, c = fix_errors_and_covariances(read_frames_csv(Path(d) / "frames.csv"))
        ok = np.isfinite(e).all(1) & np.isfinite(c).all((1, 2))
        errs.append(e[ok])
        covs.append(c[ok])
    err, cov = np.concatenate(errs), np.concatenate(covs)
    if len(err) < MIN_FIXES:
        raise DataError(f"calibrate: {len(err)} fixes in {run_dirs}; need >= {MIN_FIXES}")
    return {**fit_fix_calibration(err, cov), "runs": [str(d) for d in run_dirs]}


__all__ = ["calibrate_fixes"]

"""``sibcl-fg calibrate``: the covariance scale of the SIBCL fixes fitted on saved runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.confidence import correlation_frames
from sibcl_fg.eval.frames_csv import read_frames_csv
from sibcl_fg.eval.run_metrics import fix_errors_and_covariances
from sibcl_fg.eval.runs import check_frames_count, read_run_summary
from sibcl_fg.fusion.calibration import fit_fix_calibration
from sibcl_fg.fusion.noise import nees
from sibcl_fg.io import refuse_incomplete

MIN_FIXES = 10
"""The fewest fixes a calibration is fitted on."""
CORRELATION_MAX_ERROR_M = 2.0
"""m: fixes further off (a wrong mode) are left out of the errors' autocorrelation."""
FIX_VARIANCES = ("fix_cov_ee", "fix_cov_nn", "fix_cov_yy")
"""The variances (diagonal) of a fix's solver covariance in ``frames.csv``."""


def check_fix_covariances(path: Path, cols: dict[str, np.ndarray]) -> None:
    """Refuse a ``frames.csv`` whose fix variances are negative, or NaN on a row with a fix:
    no solver writes them (+inf is the solver's "no information", dropped by the fit)."""
    has_fix = np.isfinite(np.stack([cols[c] for c in ("fix_east_m", "fix_north_m")], -1)).all(1)
    for c in FIX_VARIANCES:
        v = cols[c]
        bad = np.flatnonzero((v < 0) | (np.isnan(v) & has_fix))
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"{path}: row {i + 1} (frame {cols['frame'][i]}), column {c}: a fix's variance "
                f"must be >= 0 (not NaN), got {v[i]} ({bad.size} such rows); not the frames.csv "
                "of a smooth run"
            )


def _correlation(cols: dict[str, np.ndarray]) -> dict[str, float | None]:
    """Integrated autocorrelation time (frames) of a run's lateral and longitudinal fix errors
    (fixes within :data:`CORRELATION_MAX_ERROR_M`; frames in drive order)."""
    lat, lon = cols["fix_err_lateral_m"], cols["fix_err_longitudinal_m"]
    near = np.hypot(lat, lon) <= CORRELATION_MAX_ERROR_M
    return {k: correlation_frames(np.where(near, v, np.nan))
            for k, v in (("lateral", lat), ("longitudinal", lon))}  # fmt: skip


def _run_fixes(d: Path, finished: bool) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """World errors (N, 3) and solver covariances (N, 3, 3) of the fixes of run ``d`` with a
    finite error and covariance, and the autocorrelation of its errors."""
    refuse_incomplete(d)
    summary = read_run_summary(d) if finished else None
    path = d / "frames.csv"
    cols = read_frames_csv(path)
    if summary is not None:
        check_frames_count(d, summary, len(cols["frame"]))
    check_fix_covariances(path, cols)
    e, c = fix_errors_and_covariances(cols)
    ok = np.isfinite(e).all(1) & np.isfinite(c).all((1, 2))
    return e[ok], c[ok], _correlation(cols)


def calibrate_fixes(run_dirs: list[str | Path], *, finished: bool = False) -> dict[str, Any]:
    """Fit the covariance scale of the SIBCL fixes on runs (``frames.csv``, best of mode
    ``single`` on validation drives) so that the fixes are statistically consistent: returns
    ``{"cov_scale", "n_fixes", "nees_median_raw", "nees_median_scaled", "nees_mean_inliers",
    "inlier_fraction", "runs"}`` (:func:`~sibcl_fg.fusion.calibration.fit_fix_calibration`),
    and ``"correlation_frames"``: the integrated autocorrelation time of the fix errors
    (lateral, longitudinal; median over the runs, and per run), the number of frames that
    share one error (a guide to ``fusion.fix.factor_inflation``; the NEES fit sees one fix at
    a time and cannot tell).

    ``finished`` (``sibcl-fg calibrate``): a folder must be a finished smooth run (its
    ``summary.json``, whose frame count ``frames.csv`` must have), not just a ``frames.csv``.
    Bad input raises ``DataError`` naming the folder or file."""
    errs, covs, corr = [], [], []
    for d in run_dirs:
        e, c, r = _run_fixes(Path(d), finished)
        errs.append(e)
        covs.append(c)
        corr.append(r)
    err, cov = np.concatenate(errs), np.concatenate(covs)
    where = ", ".join(str(d) for d in run_dirs)
    if len(err) < MIN_FIXES:
        raise DataError(f"calibrate: {len(err)} fixes in {where}; need >= {MIN_FIXES}")
    n_ok = int(np.isfinite(nees(err, cov)).sum())
    if n_ok < MIN_FIXES:  # what fit_cov_scale needs, said before its ValueError
        raise DataError(
            f"calibrate: {n_ok} of the {len(err)} fixes in {where} have a positive-definite "
            f"covariance (frames.csv fix_cov_*); need >= {MIN_FIXES}"
        )

    def med(k: str) -> float | None:
        v = [r[k] for r in corr if r[k] is not None]
        return float(np.median(v)) if v else None

    correlation = {"lateral": med("lateral"), "longitudinal": med("longitudinal"), "runs": corr}
    return {**fit_fix_calibration(err, cov), "correlation_frames": correlation,
            "runs": [str(d) for d in run_dirs]}  # fmt: skip


__all__ = ["MIN_FIXES", "calibrate_fixes", "check_fix_covariances"]

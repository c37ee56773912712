"""Fit the fix covariance factor on validation runs: ``P exp(c0 + c1 logit(peak mass) + c2 cost
per point)`` (``model.cov_coef``), by a Student-t likelihood of the fixes' errors, its median
NEES brought to the chi-square median; print JSON with the median NEES and the AUC of the
position sigma (small sigma = good fix, error < 1 m) of each run before and after.

    python scripts/fit_fix_cov.py VAL_RUN [VAL_RUN ...] [--report RUN ...] [--out FILE]

Runs are `sibcl-fg evaluate` outputs in search mode (columns ``peak_mass``, ``cost_mean``)
evaluated with ``cov_coef`` at its default (0, 0, 0), i.e. the LM's own covariance. ``--report``
runs (e.g. held-out towns) are only scored with the fitted coefficients, never fitted on.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.confidence import (
    GOOD_FIX_M,
    auc,
    fit_cov_coef,
    kept_fixes,
    nees,
    record_column,
    record_errors,
    score_features,
)
from sibcl_fg.eval.per_frame import read_run


def load(run: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Errors (N, 3), LM covariances (N, 3, 3) and features (N, 3) of a run's kept fixes."""
    rows = read_run(run, need=("peak_mass", "cost_mean"))
    rows = [r for r, k in zip(rows, kept_fixes(rows), strict=True) if k]
    err, cov = record_errors(rows)
    X = score_features(record_column(rows, "peak_mass"), record_column(rows, "cost_mean"))
    return err, cov, X


def score(err: np.ndarray, cov: np.ndarray, X: np.ndarray, coef: np.ndarray) -> dict:
    """Median NEES and AUC of the position sigma under ``cov exp(X . coef)``."""
    f = np.exp(X @ coef)[:, None, None]
    v = nees(err, cov * f)
    sigma = np.sqrt(np.abs(cov[:, 0, 0] + cov[:, 1, 1]) * f[:, 0, 0])
    good = np.hypot(err[:, 0], err[:, 1]) < GOOD_FIX_M
    a = auc(-sigma, good)
    return {"nees_median": float(np.nanmedian(v)), "auc_sigma": a, "n": int(len(err))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--report", nargs="*", type=Path, default=[])
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    try:
        data = {str(r): load(r) for r in [*a.runs, *a.report]}
    except DataError as err:
        sys.exit(f"{err} (fit on search-mode runs)")
    fit = [data[str(r)] for r in a.runs]
    coef = fit_cov_coef(*(np.concatenate(x) for x in zip(*fit, strict=True)))
    if coef is None:
        sys.exit("fewer than 10 fixes with a finite NEES: nothing to fit")
    none = np.zeros(3)
    out = {
        "cov_coef": [float(c) for c in coef],
        "fitted_on": [str(r) for r in a.runs],
        "runs": {
            name: {
                "lm": score(*d, none),
                "fitted": score(*d, coef),
                "role": "fit" if name in {str(r) for r in a.runs} else "report",
            }
            for name, d in data.items()
        },  # fmt: skip
    }
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()

"""Fit the fix quality score on validation runs: P(position error < 1 m) from the search's peak
mass and the LM's cost per point (logistic regression); print JSON.

    python scripts/fit_quality.py RUN_DIR [RUN_DIR ...] [--precision 0.9] [--out FILE]

RUN_DIRs are `sibcl-fg evaluate` outputs of the validation towns in search mode (columns
``peak_mass``, ``cost_mean``, errors). The result ``quality_coef = (q0, q1, q2)`` goes into
the model config (``model.quality_coef``): quality = sigmoid(q0 + q1 logit(mass) + q2 cost).
``min_quality`` is the lowest threshold whose kept fixes are good with ``--precision`` on the
fitting runs (None when no threshold reaches it). Fit on validation towns only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.confidence import GOOD_FIX_M, auc, record_column, score_features
from sibcl_fg.eval.per_frame import read_run


def features(rows: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) design matrix [1, logit(mass), cost] and (N,) good-fix labels."""
    X = score_features(record_column(rows, "peak_mass"), record_column(rows, "cost_mean"))
    e = np.array([np.hypot(r["east_m"], r["north_m"]) for r in rows])
    return X, e < GOOD_FIX_M


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-3, iters: int = 50) -> np.ndarray:
    """Newton / IRLS with a small ridge (not on the intercept)."""
    w = np.zeros(X.shape[1])
    R = np.eye(X.shape[1]) * l2
    R[0, 0] = 0.0
    for _ in range(iters):
        z = np.clip(X @ w, -30, 30)
        p = 1.0 / (1.0 + np.exp(-z))
        g = X.T @ (p - y) + R @ w
        H = (X * (p * (1 - p))[:, None]).T @ X + R + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--precision", type=float, default=0.9)
    ap.add_argument("--features", choices=("both", "mass", "cost"), default="both",
                    help="which quality features to use (the other's weight is 0)")  # fmt: skip
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    rows: list[dict] = []
    for run in a.runs:
        try:
            rows += read_run(run, need=("peak_mass", "cost_mean"))
        except DataError as err:
            sys.exit(f"{err} (fit on search-mode runs)")
    X, y = features(rows)
    if y.all() or not y.any():
        sys.exit("need both good and bad fixes to fit a quality score")
    use = {"both": [0, 1, 2], "mass": [0, 1], "cost": [0, 2]}[a.features]
    w = np.zeros(3)
    w[use] = fit_logistic(X[:, use], y.astype(np.float64))
    q = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -30, 30)))
    min_q = None
    for t in np.unique(q):
        kept = q >= t
        if kept.sum() >= 5 and y[kept].mean() >= a.precision:
            min_q = float(t)
            break
    doc = {
        "quality_coef": [float(v) for v in w],
        "n": int(len(y)),
        "good_pct": float(100 * y.mean()),
        "auc_fit": auc(q, y),
        "auc_peak_mass": auc(X[:, 1], y),
        "auc_neg_cost": auc(-X[:, 2], y),
        "min_quality": min_q,
        "kept_pct_at_min_quality": None if min_q is None else float(100 * (q >= min_q).mean()),
        "precision": a.precision,
        "features": a.features,
        "runs": [str(r) for r in a.runs],
    }
    text = json.dumps(doc, indent=1)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

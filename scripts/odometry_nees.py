"""NEES of the odometry steps of a ``sibcl-fg smooth --mode odometry`` run against the truth,
under the fusion's odometry noise model (``fusion.odom``); print JSON.

    .venv/bin/python scripts/odometry_nees.py RUN_DIR [RUN_DIR ...] [key=value ...]

Per run: the path length of the truth and of the odometry (ratio), the end-point error after
aligning the first pose (the prior's error removed), the end yaw drift, and the NEES of the
per-step relative poses (3 DoF, chi2 mean 3 when the model fits; per axis: dx, dy, dyaw, mean
1 each), with its median and the share of steps over the 99 % bound (11.34). Overrides are
``FusionConfig`` keys of ``odom`` (``odom.sigma_xy_per_m=0.02``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sibcl_fg.config import load_config
from sibcl_fg.errors import ConfigError, DataError
from sibcl_fg.eval.frames_csv import read_frames_csv
from sibcl_fg.fusion import FusionConfig
from sibcl_fg.fusion.noise import nees, odom_step_covariance
from sibcl_fg.fusion.se2 import compose, inverse, wrap_rad


def _poses(cols: dict, prefix: str) -> np.ndarray:
    return np.stack([cols[f"{prefix}_east_m"], cols[f"{prefix}_north_m"],
                     np.radians(cols[f"{prefix}_yaw_deg"])], 1)  # fmt: skip


def _steps(T: np.ndarray) -> np.ndarray:
    """Relative poses (N-1, 3) in the body frame of the earlier pose."""
    return compose(inverse(T[:-1]), T[1:])


def report(run: Path, cfg: FusionConfig) -> dict:
    cols = read_frames_csv(run / "frames.csv")
    gt, est = _poses(cols, "gt"), _poses(cols, "est")
    d_gt, d_est = _steps(gt), _steps(est)
    r = d_est - d_gt
    r[:, 2] = wrap_rad(r[:, 2])
    C = odom_step_covariance(d_est, cfg.odom, np.arange(len(d_est)))  # with the startup
    d2 = nees(r, C)
    per_axis = (r**2 / np.diagonal(C, axis1=1, axis2=2)).mean(0)
    L_gt = float(np.hypot(d_gt[:, 0], d_gt[:, 1]).sum())
    L_est = float(np.hypot(d_est[:, 0], d_est[:, 1]).sum())
    # the first pose aligned: what the odometry alone adds over the drive
    T0 = compose(gt[:1], inverse(est[:1]))
    aligned = compose(np.repeat(T0, len(est), 0), est)
    end = float(np.hypot(*(aligned[-1, :2] - gt[-1, :2])))
    return {
        "run": str(run),
        "n_steps": len(r),
        "length_true_m": round(L_gt, 3),
        "length_odometry_m": round(L_est, 3),
        "length_ratio": round(L_est / L_gt, 5) if L_gt > 0 else None,
        "end_error_m": round(end, 3),
        "end_error_pct": round(100 * end / L_gt, 3) if L_gt > 0 else None,
        "end_yaw_drift_deg": round(float(np.degrees(wrap_rad(aligned[-1, 2] - gt[-1, 2]))), 3),
        "nees_mean": round(float(d2.mean()), 3),
        "nees_median": round(float(np.median(d2)), 3),
        "nees_over_99pct_share": round(float((d2 > 11.34).mean()), 4),
        "nees_per_axis_mean": [round(float(v), 3) for v in per_axis],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="smooth run folders, then key=value overrides")
    a = ap.parse_args()
    runs = [x for x in a.runs if "=" not in x]
    over = [x for x in a.runs if "=" in x]
    try:
        cfg = load_config(FusionConfig, None, over)
        rows = [report(Path(r), cfg) for r in runs]
    except (ConfigError, DataError) as err:  # one line, no traceback
        raise SystemExit(f"odometry_nees: {err}") from None
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

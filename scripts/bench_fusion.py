"""Benchmark the GTSAM fusion back end (sibcl_fg.fusion); print one JSON document.

    python scripts/bench_fusion.py [--quick] [--seed 0] [--sequences 00,01,02,03,04,05]
        [--kitti-dir ../shared/data/kitti_odometry_poses] [--fix-errors per_frame.csv ...]
        [--sigma-lat 1.5] [--sigma-lon 1.5] [--sigma-yaw 3] [--outlier-frac 0.1] [--out FILE]
        [FusionConfig key=value ...]

1. Speed: the online back end (OnlineSmoother: predict + correct + estimate per frame) in ms
   per frame over a 2000-frame simulated drive (goal <= 5 ms), and batch smoothing
   (smooth_batch, LM + Marginals) of a 4541-frame drive with a fix at every frame (goal <= 2 s).
2. Fusion only, on the real KITTI odometry ground truth (camera-0 poses, 10 Hz): each pose is
   projected on the ground plane as (x_cam, z_cam) with the heading of the camera z axis (the
   frame (x, z, -y) is right-handed, so yaw is counter-clockwise seen from above). Odometry is
   drawn with KISS-ICP-like drift (scale error 0.5 %, yaw bias 0.002 deg/m, random signs, white
   noise; seeded), satellite fixes per frame from a Gaussian in the vehicle's axes plus gross
   outliers (5-30 m), or resampled from ``sibcl-fg evaluate`` per_frame.csv files, pooled (their
   signed lateral / longitudinal / yaw errors of the camera, applied to the vehicle pose: the
   camera-IMU lever arm is ignored; failed flags; covariances rotated into the vehicle's axes
   with gt_yaw_deg; the covariance scale is fitted on the files with fit_cov_scale unless
   ``--no-fit-cov-scale``). Per sequence: ATE (RMSE and median of the position error) of
   odometry alone (anchored at the first pose), of the fixes alone, online, offline (all
   fixes, outliers left to the robust kernel) and offline_gated (only the fixes the online
   gate accepted, LM started from the online estimates);
   error-vs-distance slope (m per 100 m); median |yaw| error; fix decisions.
3. Scenarios on the first sequence: 20 % outliers (fused median), a 30 s outage in the middle
   (max error in the gap, recovery time after fixes return).

The prior of frame 0 is the true first pose with sigmas 1 m / 2 deg, for every method.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from sibcl_fg.config import ConfigError, from_dict, parse_overrides
from sibcl_fg.eval.trajectory import distance_travelled, drift_line
from sibcl_fg.fusion import (
    FusionConfig,
    OnlineSmoother,
    fit_cov_scale,
    smooth_batch,
    smooth_online,
    world_to_body_cov,
)
from sibcl_fg.fusion.se2 import dead_reckon, wrap_rad
from sibcl_fg.fusion.simulate import (
    FixErrorModel,
    OdomDriftModel,
    curvy_path,
    draw_fixes,
    drift_odometry,
    lat_lon_cov_to_world,
    lat_lon_to_world,
    position_errors_m,
    yaw_errors_rad,
)

DT_S = 0.1  # s, KITTI frame period (10 Hz)
PRIOR_COV = np.diag([1.0, 1.0, math.radians(2.0) ** 2])  # m^2, m^2, rad^2
DEFAULT_KITTI_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
DEFAULT_KITTI_DIR = DEFAULT_KITTI_DIR / "kitti_odometry_poses"
OUTAGE_S = 30.0  # s, scenario outage length


# ---- inputs ----------------------------------------------------------------------------------
def load_kitti_planar(path: Path) -> np.ndarray:
    """KITTI odometry poses (3x4 row-major camera-0 to world per line) -> planar (N, 3):
    (x_cam, z_cam) and the heading atan2(R_22, R_02) of the camera z axis in that plane."""
    T = np.loadtxt(path, dtype=float).reshape(-1, 3, 4)
    return np.stack([T[:, 0, 3], T[:, 2, 3], np.arctan2(T[:, 2, 2], T[:, 0, 2])], -1)


class FixErrorTable:
    """Per-frame errors of ``sibcl-fg evaluate`` per_frame.csv files (pooled), to resample from."""

    def __init__(self, paths: list[Path]) -> None:
        rows: list[dict[str, str]] = []
        for path in paths:
            with open(path, newline="") as fh:
                rows += list(csv.DictReader(fh))
        if not rows:
            raise ValueError(f"{paths}: no rows")
        need = ["lateral_m", "longitudinal_m", "yaw_deg", "failed", "gt_yaw_deg"]
        need += ["cov_ee", "cov_en", "cov_ey", "cov_nn", "cov_ny", "cov_yy"]
        missing = [c for c in need if c not in rows[0]]
        if missing:
            raise ValueError(f"{paths}: missing columns {missing}")

        def col(name: str) -> np.ndarray:
            return np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])

        self.paths = paths
        self.lat_m, self.lon_m = col("lateral_m"), col("longitudinal_m")
        self.yaw_rad = np.radians(col("yaw_deg"))
        self.failed = col("failed") > 0.5
        ee, en, ey = col("cov_ee"), col("cov_en"), col("cov_ey")
        nn, ny, yy = col("cov_nn"), col("cov_ny"), col("cov_yy")
        cov_world = np.stack(
            [np.stack([ee, en, ey], -1), np.stack([en, nn, ny], -1), np.stack([ey, ny, yy], -1)],
            -2,
        )
        heading = np.radians(col("gt_yaw_deg"))
        # world -> body (x fwd, y left) -> (lateral = -y, longitudinal = x, yaw)
        P = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        self.cov_lly = P.T @ world_to_body_cov(cov_world, heading) @ P
        ok = ~self.failed & np.isfinite(self.cov_lly).all((-1, -2))
        err_world = np.stack([self.lat_m, self.lon_m, self.yaw_rad], -1)  # same metric, own axes
        self.cov_scale = (
            fit_cov_scale(err_world[ok], self.cov_lly[ok]) if ok.sum() >= 3 else float("nan")
        )

    def draw(
        self, T_gt: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fixes (N, 3), world covariances (N, 3, 3), failed flags (N,) for a trajectory."""
        idx = rng.integers(0, len(self.lat_m), len(T_gt))
        yaw = T_gt[:, 2]
        fix = T_gt.copy()
        fix[:, :2] += lat_lon_to_world(self.lat_m[idx], self.lon_m[idx], yaw)
        fix[:, 2] = wrap_rad(yaw + self.yaw_rad[idx])
        cov = lat_lon_cov_to_world(self.cov_lly[idx], fix[:, 2])
        return fix, cov, self.failed[idx]


def kiss_like_drift(rng: np.random.Generator) -> OdomDriftModel:
    """0.5 % scale error and 0.002 deg/m yaw bias, each with a random sign."""
    return OdomDriftModel(
        scale_error=0.005 * rng.choice([-1.0, 1.0]),
        yaw_bias_deg_per_m=0.002 * rng.choice([-1.0, 1.0]),
    )


# ---- metrics ---------------------------------------------------------------------------------
def distance_m(T_gt: np.ndarray) -> np.ndarray:
    """Distance travelled (N,) from the first frame."""
    return distance_travelled(T_gt[:, :2])


def stats(T_est: np.ndarray, T_gt: np.ndarray, dist: np.ndarray) -> dict[str, float]:
    """ATE RMSE / median (m), error slope vs distance (m per 100 m), median |yaw| (deg)."""
    e = position_errors_m(T_est, T_gt)
    ok = np.isfinite(e)
    slope = drift_line(dist[ok], e[ok])[0] if ok.sum() > 2 else None
    slope = float("nan") if slope is None else slope
    return {
        "ate_rmse_m": round(float(np.sqrt(np.mean(e[ok] ** 2))), 4),
        "ate_median_m": round(float(np.median(e[ok])), 4),
        "slope_m_per_100m": round(float(slope), 4),
        "yaw_median_deg": round(
            float(np.degrees(np.median(np.abs(yaw_errors_rad(T_est, T_gt)[ok])))), 4
        ),
    }


def run_fusion(
    cfg: FusionConfig,
    T_gt: np.ndarray,
    odom: np.ndarray,
    fix: np.ndarray,
    cov: np.ndarray,
    failed: np.ndarray,
) -> dict:
    """Online and offline fusion of one drive; returns trajectories, decisions and timings."""
    n = len(T_gt)
    dt = np.full(n - 1, DT_S)
    t0 = time.perf_counter()
    online, _, decisions = smooth_online(cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, failed)
    t1 = time.perf_counter()
    use = np.isfinite(fix).all(-1) & ~failed
    offline, _ = smooth_batch(cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, use)
    t2 = time.perf_counter()
    used_online = np.array([d.used for d in decisions])
    offline_gated, _ = smooth_batch(
        cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, used_online, initial=online
    )
    return {
        "online": online,
        "offline": offline,
        "offline_gated": offline_gated,
        "decisions": decisions,
        "online_ms_per_frame": (t1 - t0) / n * 1e3,
        "offline_s": t2 - t1,
    }


def sequence_row(
    cfg: FusionConfig,
    name: str,
    T_gt: np.ndarray,
    rng: np.random.Generator,
    fix_model: FixErrorModel,
    table: FixErrorTable | None,
) -> dict:
    """All methods on one sequence."""
    drift = kiss_like_drift(rng)
    odom = drift_odometry(T_gt, drift, rng)
    if table is None:
        fix, cov, _ = draw_fixes(T_gt, fix_model, rng)
        failed = np.zeros(len(T_gt), bool)
    else:
        fix, cov, failed = table.draw(T_gt, rng)
    res = run_fusion(cfg, T_gt, odom, fix, cov, failed)
    dist = distance_m(T_gt)
    fix_only = np.where(failed[:, None], np.nan, fix)
    return {
        "sequence": name,
        "frames": len(T_gt),
        "length_m": round(float(dist[-1]), 1),
        "odom_drift": {
            "scale_error": drift.scale_error,
            "yaw_bias_deg_per_m": drift.yaw_bias_deg_per_m,
        },
        "odometry": stats(dead_reckon(T_gt[0], odom), T_gt, dist),
        "fixes": stats(fix_only, T_gt, dist),
        "online": stats(res["online"], T_gt, dist),
        "offline": stats(res["offline"], T_gt, dist),
        "offline_gated": stats(res["offline_gated"], T_gt, dist),
        "decisions": dict(Counter(d.reason for d in res["decisions"])),
        "online_ms_per_frame": round(res["online_ms_per_frame"], 3),
        "offline_s": round(res["offline_s"], 3),
    }


def outlier_scenario(
    cfg: FusionConfig, T_gt: np.ndarray, rng: np.random.Generator, fix_model: FixErrorModel
) -> dict:
    """20 % gross outliers: fused medians and how many outliers got through the gate."""
    model = FixErrorModel(**{**fix_model.__dict__, "outlier_frac": 0.2})
    odom = drift_odometry(T_gt, kiss_like_drift(rng), rng)
    fix, cov, outlier = draw_fixes(T_gt, model, rng)
    res = run_fusion(cfg, T_gt, odom, fix, cov, np.zeros(len(T_gt), bool))
    used = np.array([d.used for d in res["decisions"]])
    return {
        "outlier_frac": 0.2,
        "fixes_median_m": round(float(np.median(position_errors_m(fix, T_gt))), 4),
        "online_median_m": round(float(np.median(position_errors_m(res["online"], T_gt))), 4),
        "offline_median_m": round(float(np.median(position_errors_m(res["offline"], T_gt))), 4),
        "offline_gated_median_m": round(
            float(np.median(position_errors_m(res["offline_gated"], T_gt))), 4
        ),
        "outliers_used_online": int((used & outlier).sum()),
        "outliers": int(outlier.sum()),
        "inliers_rejected_online": int((~used & ~outlier).sum()),
    }


def outage_scenario(
    cfg: FusionConfig, T_gt: np.ndarray, rng: np.random.Generator, fix_model: FixErrorModel
) -> dict:
    """No fixes for 30 s in the middle: max error in the gap, recovery after fixes return.

    Recovery time: from the first frame with fixes again to the first frame from which the
    online error stays below the threshold (2x the median online error before the gap, at
    least 0.5 m) for 1 s.
    """
    n = len(T_gt)
    gap = int(round(OUTAGE_S / DT_S))
    if n < gap + 200:
        return {"skipped": f"sequence too short ({n} frames) for a {OUTAGE_S:.0f} s outage"}
    g0 = (n - gap) // 2
    g1 = g0 + gap
    odom = drift_odometry(T_gt, kiss_like_drift(rng), rng)
    fix, cov, _ = draw_fixes(T_gt, fix_model, rng)
    fix[g0:g1] = np.nan
    res = run_fusion(cfg, T_gt, odom, fix, cov, np.zeros(n, bool))
    e_on = position_errors_m(res["online"], T_gt)
    e_off = position_errors_m(res["offline"], T_gt)
    threshold = max(0.5, 2.0 * float(np.median(e_on[:g0])))
    hold = int(round(1.0 / DT_S))
    below = e_on < threshold
    recovery = next((k for k in range(g1, n - hold) if below[k : k + hold].all()), None)
    # odometry alone across the gap, anchored at the online estimate where the gap starts
    dr = dead_reckon(res["online"][g0 - 1], odom[g0 - 1 : g1 - 1])
    return {
        "outage_s": OUTAGE_S,
        "gap_frames": [int(g0), int(g1)],
        "gap_length_m": round(float(distance_m(T_gt[g0 - 1 : g1])[-1]), 1),
        "online_max_err_in_gap_m": round(float(e_on[g0:g1].max()), 3),
        "offline_max_err_in_gap_m": round(float(e_off[g0:g1].max()), 3),
        "odometry_from_gap_start_max_err_m": round(
            float(position_errors_m(dr, T_gt[g0 - 1 : g1]).max()), 3
        ),
        "recovery_threshold_m": round(threshold, 3),
        "online_recovery_s": None if recovery is None else round((recovery - g1) * DT_S, 2),
        "online_err_at_return_m": round(float(e_on[g1]), 3),
    }


# ---- speed -----------------------------------------------------------------------------------
def bench_speed(cfg: FusionConfig, n_online: int, n_batch: int, repeats: int, seed: int) -> dict:
    """Online ms per frame (mean over the drive) and batch seconds (best and mean of repeats)."""
    rng = np.random.default_rng(seed)
    model = FixErrorModel(sigma_lat_m=1.5, sigma_lon_m=1.5, sigma_yaw_deg=3.0, outlier_frac=0.1)

    T_gt = curvy_path(n_online, DT_S, seed=seed)
    odom = drift_odometry(T_gt, OdomDriftModel(), rng)
    fix, cov, _ = draw_fixes(T_gt, model, rng)
    per_frame_ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sm = OnlineSmoother(cfg, T_gt[0], PRIOR_COV)
        sm.correct(fix[0], cov[0])
        sm.estimate()
        for k in range(1, n_online):
            sm.predict(odom[k - 1], DT_S)
            sm.correct(fix[k], cov[k])
            sm.estimate()
        per_frame_ms.append((time.perf_counter() - t0) / n_online * 1e3)

    T_gt = curvy_path(n_batch, DT_S, seed=seed + 1)
    odom = drift_odometry(T_gt, OdomDriftModel(), rng)
    fix, cov, _ = draw_fixes(T_gt, model, rng)
    dt = np.full(n_batch - 1, DT_S)
    use = np.ones(n_batch, bool)
    batch_s, batch_nocov_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        smooth_batch(cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, use)
        t1 = time.perf_counter()
        smooth_batch(cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, use, compute_covariance=False)
        batch_s.append(t1 - t0)
        batch_nocov_s.append(time.perf_counter() - t1)
    return {
        "online_frames": n_online,
        "online_ms_per_frame_mean": round(float(np.mean(per_frame_ms)), 3),
        "online_ms_per_frame_best_run": round(float(np.min(per_frame_ms)), 3),
        "online_goal_ms": 5.0,
        "batch_frames": n_batch,
        "batch_s_best": round(float(np.min(batch_s)), 3),
        "batch_s_mean": round(float(np.mean(batch_s)), 3),
        "batch_no_covariance_s_best": round(float(np.min(batch_nocov_s)), 3),
        "batch_goal_s": 2.0,
        "repeats": repeats,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short run: fewer frames, seq 03, 04")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sequences", default="00,01,02,03,04,05")
    ap.add_argument("--kitti-dir", type=Path, default=DEFAULT_KITTI_DIR)
    ap.add_argument(
        "--fix-errors", type=Path, nargs="+", default=None, help="per_frame.csv file(s) to resample"
    )
    ap.add_argument("--no-fit-cov-scale", action="store_true")
    ap.add_argument("--sigma-lat", type=float, default=1.5, help="m, lateral fix sigma")
    ap.add_argument("--sigma-lon", type=float, default=1.5, help="m, longitudinal fix sigma")
    ap.add_argument("--sigma-yaw", type=float, default=3.0, help="deg, yaw fix sigma")
    ap.add_argument("--outlier-frac", type=float, default=0.1, help="fraction of 5-30 m errors")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    ap.add_argument(
        "overrides", nargs="*", help="FusionConfig key=value (e.g. map_bias.enabled=false)"
    )
    args = ap.parse_args(argv)

    try:
        fusion = parse_overrides(args.overrides)
        cfg = from_dict(FusionConfig, fusion)
    except ConfigError as err:
        raise SystemExit(f"bench_fusion: {err}") from None
    fix_model = FixErrorModel(
        sigma_lat_m=args.sigma_lat,
        sigma_lon_m=args.sigma_lon,
        sigma_yaw_deg=args.sigma_yaw,
        outlier_frac=args.outlier_frac,
    )
    doc: dict = {
        "meta": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "load_avg_1m": round(os.getloadavg()[0], 2),
            "quick": args.quick,
            "seed": args.seed,
            "argv": sys.argv[1:] if argv is None else argv,
        }
    }
    t_all = time.perf_counter()
    n_online, n_batch, repeats = (500, 4541, 1) if args.quick else (2000, 4541, 3)
    doc["speed"] = bench_speed(cfg, n_online, n_batch, repeats, args.seed)

    table = None
    if args.fix_errors is not None:
        table = FixErrorTable(args.fix_errors)
        fitted = table.cov_scale
        if not args.no_fit_cov_scale and math.isfinite(fitted):
            cfg.fix.cov_scale = fitted
        doc["fix_errors"] = {
            "files": [str(p) for p in args.fix_errors],
            "rows": len(table.lat_m),
            "failed": int(table.failed.sum()),
            "fitted_cov_scale": round(fitted, 4),
            "cov_scale_used": round(cfg.fix.cov_scale, 4),
        }
    else:
        doc["fix_errors"] = {"model": fix_model.__dict__}

    sequences = ["03", "04"] if args.quick else [s.strip() for s in args.sequences.split(",")]
    kitti_dir = args.kitti_dir.resolve()
    if not kitti_dir.is_dir():
        doc["kitti"] = {"skipped": f"KITTI odometry poses not found at {kitti_dir}"}
    else:
        rows, scenarios = [], {}
        for seq in sequences:
            path = kitti_dir / f"{seq}.txt"
            if not path.is_file():
                rows.append({"sequence": seq, "skipped": f"{path} not found"})
                continue
            T_gt = load_kitti_planar(path)
            rng = np.random.default_rng([args.seed, int(seq)])
            rows.append(sequence_row(cfg, seq, T_gt, rng, fix_model, table))
            if not scenarios:
                # the scenarios draw Gaussian fixes with honest covariances: no fitted scale
                scfg = from_dict(FusionConfig, fusion)
                srng = np.random.default_rng([args.seed, int(seq), 1])
                scenarios = {
                    "sequence": seq,
                    "fix_model": "gaussian (the --sigma-* options), cov_scale 1",
                    "outliers_20pct": outlier_scenario(scfg, T_gt, srng, fix_model),
                    "outage_30s": outage_scenario(scfg, T_gt, srng, fix_model),
                }
        doc["kitti"] = {"dir": str(kitti_dir), "sequences": rows, "scenarios": scenarios}
    doc["meta"]["total_s"] = round(time.perf_counter() - t_all, 2)
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

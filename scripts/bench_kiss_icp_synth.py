"""KISS-ICP drift on generated drives of the synthetic world, one per town style.

Prints JSON: per style the path length, the end-point drift, the KITTI-style relative
translation error (mean over all sub-paths of 100 m, in % of their length) and the yaw lead
of the odometry in ms (its yaw minus the truth's, fitted as offset + drift + lead x yaw rate:
KISS-ICP's own pose, the sweep's end, leads the frame's mid-sweep time by ~50 ms;
``--pose-time-frac 1.0`` shows it, the default 0.5 removes it).

    .venv/bin/python scripts/bench_kiss_icp_synth.py [--frames 400] [--size 400]
        [--pose-time-frac 0.5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from sibcl_fg.data.calib import KittiCalib
from sibcl_fg.eval.trajectory import distance_travelled, position_errors, rpe
from sibcl_fg.odometry.kiss import KissConfig, KissOdometry
from sibcl_fg.synth.drives import DriveConfig, generate_drives
from sibcl_fg.synth.export import moving_cars_at
from sibcl_fg.synth.lidar_sim import LidarConfig, simulate_scan
from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.town import generate_town
from sibcl_fg.synth.world import TOWN_STYLES, TownConfig


def relative_translation_error(T_gt: np.ndarray, T_est: np.ndarray, seg_m: float) -> float:
    """KITTI-style t_rel: mean ||err|| / seg_m over sub-paths of length seg_m from every 5th
    frame, in % (:func:`sibcl_fg.eval.trajectory.rpe`; NaN when the drive is shorter)."""
    t_rel = rpe(T_gt, T_est, delta_m=seg_m, step=5)["t_rel_percent"]
    return float("nan") if t_rel is None else float(t_rel)


def yaw_lead_ms(T_gt: np.ndarray, T_est: np.ndarray, t_s: np.ndarray) -> float:
    """ms by which the odometry's yaw leads the truth's: the least-squares ``c`` of
    ``yaw_est - yaw_gt = a + b t + c d(yaw_gt)/dt`` (both relative to their first frame)."""
    yaw = lambda T: np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))  # noqa: E731
    y_gt, y_est = yaw(T_gt), yaw(T_est)
    e = (y_est - y_est[0]) - (y_gt - y_gt[0])
    A = np.c_[np.ones_like(t_s), t_s - t_s[0], np.gradient(y_gt, t_s)]
    return float(1000.0 * np.linalg.lstsq(A, e, rcond=None)[0][2])


def run_style(style: str, seed: int, frames: int, size_m: float,
              pose_time_frac: float = 0.5) -> dict:  # fmt: skip
    calib = KittiCalib()
    town = generate_town(TownConfig(style=style, seed=seed, size_m=size_m))
    drive = generate_drives(town, 1, DriveConfig(n_frames=frames, seed=seed))[0]
    caster = SceneCaster(town)
    rng = np.random.default_rng(seed)
    odo = KissOdometry(KissConfig(pose_time_frac=pose_time_frac))
    T_velo2imu = calib.T_velo2imu

    def pose_velo_at(t: np.ndarray) -> np.ndarray:
        return drive.pose_at(t) @ T_velo2imu

    T_est, T_gt = [], []
    t0 = time.perf_counter()
    t_odo = 0.0
    for k, t in enumerate(drive.timestamps_s):
        scan = simulate_scan(
            caster,
            town,
            pose_velo_at,
            float(t),
            LidarConfig(),
            rng,
            dynamic_at=lambda tt: moving_cars_at(town, drive, tt, 4.0),
        )
        s = time.perf_counter()
        T_est.append(odo.register(scan.points[:, :3], scan.time_frac))
        t_odo += time.perf_counter() - s
        T_gt.append(drive.T_imu2enu[k] @ T_velo2imu)
    T_gt = np.stack(T_gt)
    T_gt = np.linalg.inv(T_gt[0]) @ T_gt
    T_est = np.stack(T_est)
    length = float(distance_travelled(T_gt[:, :3, 3])[-1])
    end_err = float(position_errors(T_gt[-1:, :3, 3], T_est[-1:, :3, 3])[0])
    return {
        "frames": frames,
        "path_m": round(length, 1),
        "end_drift_m": round(end_err, 3),
        "end_drift_pct": round(100 * end_err / max(length, 1e-9), 3),
        "t_rel_100m_pct": round(relative_translation_error(T_gt, T_est, 100.0), 3),
        "yaw_lead_ms": round(yaw_lead_ms(T_gt, T_est, np.asarray(drive.timestamps_s)), 1),
        "kiss_icp_ms_per_scan": round(1000 * t_odo / frames, 1),
        "total_s": round(time.perf_counter() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--size", type=float, default=400.0, help="town size (m)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--styles", default=",".join(TOWN_STYLES))
    ap.add_argument(
        "--pose-time-frac",
        type=float,
        default=0.5,
        help="sweep fraction of the returned pose (KissConfig.pose_time_frac)",
    )
    args = ap.parse_args()
    out = {s: run_style(s, args.seed, args.frames, args.size, args.pose_time_frac)
           for s in args.styles.split(",")}  # fmt: skip
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()

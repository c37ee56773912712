"""Time the synthetic camera and LiDAR at full KITTI size on a 500 m town; print JSON.

    python scripts/bench_sensors.py [--style suburb] [--size 500] [--frames 5] [--pictures DIR]

Uses `generate_town` of `sibcl_fg/synth/town.py` when it exists, else falls back to
`tiny_town(size_m=SIZE)` (a 500 m terrain with one crossing and few objects) and says so in the
JSON (`"town": "tiny_town fallback ..."`). `--pictures DIR` also writes `cam.png` (the first
camera frame) and `lidar_bev.png` (a bird's-eye view of the first scan, 0.1 m per pixel,
grey = reflectance on the ground, colour = height above the ground).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from sibcl_fg.data.calib import IMU_HEIGHT_M, KittiCalib
from sibcl_fg.synth.camera_sim import render_camera
from sibcl_fg.synth.lidar_sim import LidarConfig, simulate_scan
from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.tiny import tiny_town
from sibcl_fg.synth.world import TownConfig


def make_town(style: str, size: float, seed: int):
    """(town, description): the procedural generator's town, or the tiny_town fallback."""
    fallback = f"tiny_town fallback (size {size:g} m)"
    try:
        from sibcl_fg.synth.town import generate_town  # the procedural generator
    except ImportError as e:
        return tiny_town(size_m=size), f"{fallback}: {e}"
    try:
        town = generate_town(TownConfig(style=style, seed=seed, size_m=size))
    except Exception as e:  # report, then benchmark the fallback
        return tiny_town(size_m=size), f"{fallback}: generate_town failed: {e!r}"
    return town, f"generate_town {style} seed {seed}"


def road_pose(town, k: int = 0) -> tuple[np.ndarray, float]:
    """A vehicle pose on the right lane of the road polyline nearest the town centre."""
    polys = town.roads.polylines
    centre = np.mean(np.reshape(town.extent, (2, 2)), 0)
    j = int(np.argmin([np.min(np.linalg.norm(p - centre, axis=1)) for p in polys]))
    p = polys[(j + k) % len(polys)]
    i = max(1, min(len(p) - 2, len(p) // 3))
    d = p[i + 1] - p[i]
    yaw = float(np.arctan2(d[1], d[0]))
    width = float(town.roads.widths_m[(j + k) % len(polys)])
    right = np.array([np.sin(yaw), -np.cos(yaw)])
    xy = p[i] + right * width / 4
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [xy[0], xy[1], float(town.terrain.height(xy[0], xy[1])) + IMU_HEIGHT_M]
    return T, yaw


def lidar_bev(points: np.ndarray, half_m: float = 50.0, res: float = 0.1) -> np.ndarray:
    n = int(2 * half_m / res)
    img = np.zeros((n, n, 3), np.uint8)
    p = points
    u = ((p[:, 0] + half_m) / res).astype(int)
    v = ((half_m - p[:, 1]) / res).astype(int)
    ok = (u >= 0) & (u < n) & (v >= 0) & (v < n)
    # height above the local ground: the lowest point of each 4 m cell
    cell = np.floor(p[:, :2] / 4.0).astype(np.int64)
    key = (cell[:, 0] + 10_000) * 20_000 + (cell[:, 1] + 10_000)
    uniq, inv = np.unique(key, return_inverse=True)
    low = np.full(len(uniq), np.inf)
    np.minimum.at(low, inv, p[:, 2].astype(np.float64))
    hz = p[:, 2] - low[inv]
    grey = np.clip(50 + 500 * p[:, 3], 0, 255).astype(np.uint8)
    col = np.repeat(grey[:, None], 3, 1)
    high = hz > 0.3
    turbo = cv2.applyColorMap(
        np.clip(hz / 8 * 255, 0, 255).astype(np.uint8)[:, None], cv2.COLORMAP_TURBO
    )[:, 0]
    col[high] = turbo[high]
    order = np.argsort(hz[ok])  # draw high points last
    img[v[ok][order], u[ok][order]] = col[ok][order]
    return cv2.dilate(img, np.ones((2, 2), np.uint8))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--style", default="suburb")
    ap.add_argument("--size", type=float, default=500.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--pictures", type=Path, default=None)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    town, town_name = make_town(args.style, args.size, args.seed)
    t_town = time.perf_counter() - t0
    t0 = time.perf_counter()
    caster = SceneCaster(town)
    t_caster = time.perf_counter() - t0

    cal = KittiCalib()
    T_imu, yaw = road_pose(town)
    speed = 10.0
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])

    def T_imu_at(t: float) -> np.ndarray:
        T = T_imu.copy()
        T[:3, 3] += fwd * speed * t
        T[2, 3] = float(town.terrain.height(T[0, 3], T[1, 3])) + IMU_HEIGHT_M
        return T

    def pose_velo_at(ts: np.ndarray) -> np.ndarray:
        return np.stack([T_imu_at(float(t)) @ cal.T_velo2imu for t in np.atleast_1d(ts)])

    sun = np.array([0.4, -0.5, 0.77])
    cfg = LidarConfig()
    # warm-up (first-call costs), then timed frames
    render_camera(caster, town, T_imu @ cal.T_cam2imu, cal.K, cal.image_size, sun, 1.0, None)
    cam_t, lid_t, n_pts = [], [], []
    for i in range(args.frames):
        t = 0.1 * i
        dyn = town.moving_cars.at(t)
        rng = np.random.default_rng(i)
        a = time.perf_counter()
        img, depth = render_camera(
            caster, town, T_imu_at(t) @ cal.T_cam2imu, cal.K, cal.image_size, sun, 1.0, rng, dyn
        )
        b = time.perf_counter()
        scan = simulate_scan(caster, town, pose_velo_at, t, cfg, rng, town.moving_cars.at)
        c = time.perf_counter()
        cam_t.append(b - a)
        lid_t.append(c - b)
        n_pts.append(len(scan.points))
        if i == 0 and args.pictures is not None:
            args.pictures.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(args.pictures / "cam.png"), img[..., ::-1])
            cv2.imwrite(str(args.pictures / "lidar_bev.png"), lidar_bev(scan.points))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    out = {
        "town": town_name,
        "town_size_m": args.size,
        "cpu_cores": cores,
        "triangles": int(caster.n_triangles),
        "town_build_s": round(t_town, 3),
        "caster_build_s": round(t_caster, 3),
        "image_size": list(cal.image_size),
        "camera_s_per_frame": round(float(np.mean(cam_t)), 4),
        "camera_s_max": round(float(np.max(cam_t)), 4),
        "lidar_s_per_scan": round(float(np.mean(lid_t)), 4),
        "lidar_s_max": round(float(np.max(lid_t)), 4),
        "lidar_points_per_scan": int(np.mean(n_pts)),
        "lidar_rays_per_scan": int(cfg.n_beams * round(360 / cfg.az_step_deg)),
        "frames": args.frames,
        "goal_camera_s": 1.0,
        "goal_lidar_s": 0.3,
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

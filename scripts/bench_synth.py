"""Benchmark of the synthetic world's export (prints JSON).

* seconds per frame at full KITTI size (1242 x 375 camera, 64-beam LiDAR at 0.17 deg, OXTS):
  the sensor simulation alone (camera, LiDAR, OXTS) and the whole export of a frame (with PNG
  encoding, the .bin, the satmap crop and the files);
* seconds for the satellite tiles of a town (default 500 m core + 150 m margins): building the
  ray caster, rendering the mosaic and its truth rasters, writing the XYZ and truth tiles.

Usage: `python scripts/bench_synth.py [--style suburb] [--seed 3] [--size 500] [--frames 5]`.
Goals (issue 3, 2 CPU cores): <= 1.5 s a frame, <= 60 s for the tiles of a 500 m town.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--style", default="suburb")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--size", type=float, default=500.0, help="town core side (m)")
    ap.add_argument("--frames", type=int, default=5, help="frames to time")
    args = ap.parse_args()

    from sibcl_fg.data.calib import KittiCalib
    from sibcl_fg.geometry.geodesy import LocalFrame
    from sibcl_fg.synth.camera_sim import render_camera
    from sibcl_fg.synth.drives import DriveConfig, generate_drives
    from sibcl_fg.synth.export import (
        ExportOptions,
        export_town,
        moving_cars_at,
        town_date,
        truth_alt0,
        write_tiles,
    )
    from sibcl_fg.synth.lidar_sim import LidarConfig, simulate_scan
    from sibcl_fg.synth.oxts_sim import ImuNoise, drive_to_oxts
    from sibcl_fg.synth.satellite_sim import SatelliteConfig, render_satellite
    from sibcl_fg.synth.scene import SceneCaster
    from sibcl_fg.synth.town import generate_town
    from sibcl_fg.synth.world import TownConfig

    res: dict = {"style": args.style, "seed": args.seed, "size_m": args.size,
                 "cpu_count": os.cpu_count()}  # fmt: skip
    try:
        res["cpu_affinity"] = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        pass
    t = time.perf_counter()
    town = generate_town(TownConfig(style=args.style, seed=args.seed, size_m=args.size))
    res["town_s"] = time.perf_counter() - t
    c = town.config
    frame = LocalFrame(c.origin_lat, c.origin_lon, c.origin_alt)
    drive = generate_drives(town, 1, DriveConfig(n_frames=args.frames, seed=args.seed))[0]

    # satellite tiles of the whole town
    t = time.perf_counter()
    caster = SceneCaster(town)
    t_caster = time.perf_counter() - t
    t = time.perf_counter()
    sat = render_satellite(town, frame, SatelliteConfig(seed=args.seed), None, caster)
    t_render = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        tiles = write_tiles(Path(tmp), sat, truth_alt0([sat]))
        t_tiles = time.perf_counter() - t
    res.update(
        satellite_caster_s=t_caster,
        satellite_render_s=t_render,
        satellite_write_tiles_s=t_tiles,
        satellite_tiles_total_s=t_caster + t_render + t_tiles,
        satellite_mosaic_px=list(sat.shape),
        satellite_tiles=len(tiles),
    )

    # per-frame sensor simulation at full KITTI size
    calib = KittiCalib()
    lidar = LidarConfig()
    T_cam2imu, T_velo2imu = calib.T_cam2imu, calib.T_velo2imu

    def pose_velo_at(ts):
        return drive.pose_at(ts) @ T_velo2imu

    cam_s, lidar_s, oxts_s, n_pts = [], [], [], []
    for i, ti in enumerate(drive.timestamps_s):
        dyn = moving_cars_at(town, drive, float(ti), 4.0)
        t = time.perf_counter()
        render_camera(caster, town, drive.T_imu2enu[i] @ T_cam2imu, calib.K, calib.image_size,
                      rng=np.random.default_rng(i), dynamic=dyn)  # fmt: skip
        cam_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        scan = simulate_scan(caster, town, pose_velo_at, float(ti), lidar,
                             np.random.default_rng(i),
                             lambda tt: moving_cars_at(town, drive, tt, 4.0))  # fmt: skip
        lidar_s.append(time.perf_counter() - t)
        n_pts.append(len(scan.points))
    t = time.perf_counter()
    drive_to_oxts(drive, frame, np.random.default_rng(0), imu_noise=ImuNoise())
    oxts_s = (time.perf_counter() - t) / len(drive.timestamps_s)
    res.update(
        frames=len(drive.timestamps_s),
        camera_s_per_frame=float(np.median(cam_s)),
        lidar_s_per_frame=float(np.median(lidar_s)),
        oxts_s_per_frame=oxts_s,
        sensors_s_per_frame=float(np.median(np.add(cam_s, lidar_s)) + oxts_s),
        lidar_points_per_frame=int(np.median(n_pts)),
    )
    # the whole export of the drive (files included), per frame
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        export_town(tmp, town, [drive], frame, calib, sat, town_date(args.style, args.seed),
                    options=ExportOptions(write_tiles=False), caster=caster)  # fmt: skip
        res["export_s_per_frame"] = (time.perf_counter() - t) / len(drive.timestamps_s)
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()},
                     indent=2))  # fmt: skip


if __name__ == "__main__":
    main()

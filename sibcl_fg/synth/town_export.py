"""Write one town of a synthetic world: KITTI raw drives (camera, LiDAR, OXTS, timestamps),
satmaps, XYZ satellite and truth tiles, and gt poses. The layout and its conventions are
documented in :mod:`sibcl_fg.synth.export`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.data.calib import KittiCalib, write_kitti_calib
from sibcl_fg.geometry.geodesy import LocalFrame
from sibcl_fg.io import atomic_write_bytes, atomic_write_text
from sibcl_fg.synth.kitti_files import (
    SATMAP_SIZE_PX,
    config_dict,
    fmt_pose,
    kitti_timestamp,
    png_bytes,
    satmap_origin,
    truth_alt0,
    write_tiles,
)
from sibcl_fg.synth.oxts_sim import ImuNoise, drive_to_oxts, write_oxts_dir
from sibcl_fg.synth.satellite_sim import SatMosaic
from sibcl_fg.synth.world import Cars, Town
from sibcl_fg.synth.world_doc import DriveExport, TownExport


@dataclass
class ExportOptions:
    """Sensor options of the export that are not in the calibration."""

    lidar: Any = None  # lidar_sim.LidarConfig; None: its defaults (filled in by export_town)
    gps_noise_m: float = 0.0  # m, 1 sigma per horizontal axis (0: RTK-like truth)
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    camera_max_range_m: float = 300.0
    ego_clearance_m: float = 4.0  # moving cars closer than this to the ego IMU are dropped
    exposure_range: tuple[float, float] = (0.85, 1.2)  # per-drive base exposure (linear gain)
    sun_elevation_deg: tuple[float, float] = (25.0, 60.0)  # per-drive sun elevation range
    sun_azimuth_deg: tuple[float, float] = (100.0, 260.0)  # compass range (49 N: daytime sun)
    write_tiles: bool = True
    # the main town's imagery of one region shifted against the world (misregister.py):
    # (east0, north0, east1, north1, shift_east, shift_north) m in its local frame; None: none
    misregister: tuple[float, float, float, float, float, float] | None = None


def _subset_cars(cars: Cars, keep: np.ndarray) -> Cars:
    return Cars(
        xy=np.asarray(cars.xy).reshape(-1, 2)[keep],
        yaw=np.asarray(cars.yaw).reshape(-1)[keep],
        size_m=np.asarray(cars.size_m).reshape(-1, 3)[keep],
        colour=np.asarray(cars.colour).reshape(-1, 3)[keep],
    )


def _pose1(drive: Any, t: float) -> np.ndarray:
    return np.asarray(drive.pose_at(np.array([t], np.float64)), np.float64).reshape(-1, 4, 4)[0]


def moving_cars_at(town: Town, drive: Any, t: float, clearance_m: float) -> Cars:
    """The town's moving cars at ``t`` without those within ``clearance_m`` of the ego vehicle."""
    cars = town.moving_cars.at(float(t))
    xy = np.asarray(cars.xy, np.float64).reshape(-1, 2)
    if len(xy) == 0:
        return cars
    ego = _pose1(drive, t)[:2, 3]
    return _subset_cars(cars, np.linalg.norm(xy - ego, axis=1) > clearance_m)


def _drive_look(rng: np.random.Generator, opts: ExportOptions) -> tuple[np.ndarray, tuple]:
    """Per drive: the sun direction (ENU) and the parameters of the slow exposure drift."""
    el = math.radians(rng.uniform(*opts.sun_elevation_deg))
    az = math.radians(rng.uniform(*opts.sun_azimuth_deg))  # compass: clockwise from north
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    e0 = rng.uniform(*opts.exposure_range)
    periods = (rng.uniform(30.0, 60.0), rng.uniform(8.0, 15.0))
    phases = (rng.uniform(0, 2 * math.pi), rng.uniform(0, 2 * math.pi))
    return sun, (e0, periods, phases)


def _exposure(params: tuple, t: float) -> float:
    e0, (p1, p2), (f1, f2) = params
    return float(
        e0
        * (
            1.0
            + 0.10 * math.sin(2 * math.pi * t / p1 + f1)
            + 0.04 * math.sin(2 * math.pi * t / p2 + f2)
        )
    )


# --------------------------------------------------------------------------- one town
@dataclass
class _TownWriter:
    """What writing the drives of one town shares."""

    out_root: Path
    town: Town
    frame: LocalFrame
    calib: KittiCalib
    sat: SatMosaic
    date: str
    opts: ExportOptions
    lidar_cfg: Any  # lidar_sim.LidarConfig
    caster: Any  # scene.SceneCaster of the town
    progress: Callable[[int], None] | None

    @property
    def seed(self) -> int:
        return int(self.town.config.seed)

    def write_drive(self, drive: Any, number: int) -> DriveExport:
        """One drive: OXTS, gt poses, then per frame image, scan and satmap, then the
        timestamp files."""
        date, seed, opts = self.date, self.seed, self.opts
        folder = f"{date}_drive_{number:04d}_sync"
        ddir = self.out_root / "raw_data" / date / folder
        times = np.asarray(drive.timestamps_s, np.float64)
        n = len(times)
        sun, look = _drive_look(np.random.default_rng([seed, 105, number]), opts)
        oxts = drive_to_oxts(
            drive,
            self.frame,
            np.random.default_rng([seed, 104, number]),
            gps_noise_m=opts.gps_noise_m,
            imu_noise=opts.imu_noise,
        )
        stamps = [kitti_timestamp(date, t) for t in times]
        write_oxts_dir(ddir / "oxts", oxts, stamps)
        T_imu = np.asarray(drive.T_imu2enu, np.float64).reshape(n, 4, 4)
        poses_txt = "".join(fmt_pose(T @ self.calib.T_cam2imu) + "\n" for T in T_imu)
        atomic_write_text(self.out_root / "gt_poses" / f"{folder}.txt", poses_txt)
        keys, t_starts, t_ends = [], [], []
        for i, t in enumerate(times):
            t_start, t_end = self._write_frame(drive, number, folder, i, float(t), T_imu[i],
                                               oxts[i], sun, look)  # fmt: skip
            keys.append(f"{date}/{folder}/{i:010d}.png")
            t_starts.append(t_start)
            t_ends.append(t_end)
            if self.progress is not None:
                self.progress(1)
        _write_timestamps(ddir, stamps, t_starts, t_ends)
        return DriveExport(
            folder=folder,
            name=str(getattr(drive, "name", folder)),
            number=number,
            n_frames=n,
            t_start_s=float(times[0]) if n else 0.0,
            t_end_s=float(times[-1]) if n else 0.0,
            sun_dir_enu=[float(v) for v in sun],
            frame_keys=keys,
        )

    def _write_frame(
        self,
        drive: Any,
        number: int,
        folder: str,
        i: int,
        t: float,
        T_imu: np.ndarray,
        oxts_i: np.ndarray,
        sun: np.ndarray,
        look: tuple,
    ) -> tuple[str, str]:
        """Frame ``i`` at world time ``t``: camera image, LiDAR scan and satmap; returns the
        KITTI timestamps of the scan's start and end."""
        from sibcl_fg.synth.camera_sim import render_camera
        from sibcl_fg.synth.lidar_sim import simulate_scan

        town, calib, opts, seed, date = self.town, self.calib, self.opts, self.seed, self.date
        ddir = self.out_root / "raw_data" / date / folder
        name = f"{i:010d}"
        T_velo2imu = calib.T_velo2imu

        def pose_velo_at(ts: np.ndarray) -> np.ndarray:
            return np.asarray(drive.pose_at(np.asarray(ts, np.float64)), np.float64) @ T_velo2imu

        def dyn_at(tt: float) -> Cars:
            return moving_cars_at(town, drive, tt, opts.ego_clearance_m)

        image, _ = render_camera(
            self.caster,
            town,
            T_imu @ calib.T_cam2imu,
            calib.K,
            tuple(int(v) for v in calib.image_size),
            sun_dir_enu=sun,
            exposure=_exposure(look, t),
            rng=np.random.default_rng([seed, 102, number, i]),
            dynamic=dyn_at(t),
            max_range=opts.camera_max_range_m,
        )
        atomic_write_bytes(ddir / "image_02" / "data" / f"{name}.png", png_bytes(image))
        scan = simulate_scan(
            self.caster,
            town,
            pose_velo_at,
            t,
            self.lidar_cfg,
            np.random.default_rng([seed, 103, number, i]),
            dynamic_at=dyn_at,
        )
        pts = np.ascontiguousarray(scan.points, dtype="<f4")
        atomic_write_bytes(ddir / "velodyne_points" / "data" / f"{name}.bin", pts.tobytes())
        gx0, gy0 = satmap_origin(oxts_i[0], oxts_i[1], self.sat.zoom, self.sat.scale)
        patch, _, _ = self.sat.crop(gx0, gy0, SATMAP_SIZE_PX, SATMAP_SIZE_PX)
        atomic_write_bytes(
            self.out_root / "satmap" / date / folder / f"{name}.png", png_bytes(patch)
        )
        return kitti_timestamp(date, scan.t_start), kitti_timestamp(date, scan.t_end)


def _write_timestamps(
    ddir: Path, stamps: list[str], t_starts: list[str], t_ends: list[str]
) -> None:
    """The camera and LiDAR timestamp files of a drive."""
    lines = "".join(f"{s}\n" for s in stamps)
    atomic_write_text(ddir / "image_02" / "timestamps.txt", lines)
    atomic_write_text(ddir / "velodyne_points" / "timestamps.txt", lines)
    atomic_write_text(
        ddir / "velodyne_points" / "timestamps_start.txt", "".join(f"{s}\n" for s in t_starts)
    )
    atomic_write_text(
        ddir / "velodyne_points" / "timestamps_end.txt", "".join(f"{s}\n" for s in t_ends)
    )


def export_town(
    out_root: str | Path,
    town: Town,
    drives: Sequence[Any],
    frame: LocalFrame,
    calib: KittiCalib,
    sat: SatMosaic,
    date: str,
    *,
    role: str = "main",
    options: ExportOptions | None = None,
    truth_alt0_m: float | None = None,
    caster: Any = None,
    first_drive_number: int = 1,
    progress: Callable[[int], None] | None = None,
) -> TownExport:
    """Write one town: KITTI raw drives, satmaps, XYZ tiles, truth tiles and gt poses.

    ``drives`` come from the drive generator (``timestamps_s``, ``T_imu2enu``, ``pose_at``,
    velocities...); ``frame`` is the town's local frame (the drives' poses are in it); ``sat``
    its satellite mosaic. Split files and ``world.json`` are written by :func:`write_world`.
    ``truth_alt0_m`` defaults to :func:`truth_alt0` of ``sat`` (pass one value for all towns
    of an export that share the tile folders). ``progress(n)`` is called after each frame.
    """
    from sibcl_fg.synth.lidar_sim import LidarConfig
    from sibcl_fg.synth.scene import SceneCaster

    out_root = Path(out_root)
    opts = options or ExportOptions()
    lidar_cfg = opts.lidar if opts.lidar is not None else LidarConfig()
    alt0 = truth_alt0([sat]) if truth_alt0_m is None else float(truth_alt0_m)
    caster = caster if caster is not None else SceneCaster(town)
    if opts.misregister is not None and role == "main":
        from sibcl_fg.synth.misregister import Misregistration, misregister

        sat = misregister(sat, frame, Misregistration.parse(opts.misregister))
    write_kitti_calib(calib, out_root / "raw_data" / date)
    tiles = write_tiles(out_root, sat, alt0) if opts.write_tiles else []
    writer = _TownWriter(out_root, town, frame, calib, sat, date, opts, lidar_cfg, caster,
                         progress)  # fmt: skip
    records = [writer.write_drive(d, first_drive_number + k) for k, d in enumerate(drives)]
    h, w = sat.shape
    mosaic = {"px0": sat.px0, "py0": sat.py0, "width": w, "height": h, "zoom": sat.zoom,
              "scale": sat.scale}  # fmt: skip
    if opts.misregister is not None and role == "main":
        mosaic["misregister_m"] = [float(v) for v in opts.misregister]
    return TownExport(
        role=role,
        date=date,
        style=str(town.config.style),
        seed=writer.seed,
        frame=frame,
        town_config=config_dict(town.config),
        mosaic=mosaic,
        tiles=tiles,
        truth_alt0_m=alt0,
        drives=records,
    )

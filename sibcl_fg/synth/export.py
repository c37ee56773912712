"""Write a synthetic world in the layouts users have on disk (the loaders read only these).

Layout under ``out_root`` (``<date>`` e.g. ``2030_01_11``, ``<drive>`` =
``<date>_drive_<NNNN>_sync``, ``<frame>`` = 10 digits from 0)::

    raw_data/<date>/calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt     KITTI calibration text
    raw_data/<date>/<drive>/image_02/data/<frame>.png                  rectified RGB camera
    raw_data/<date>/<drive>/image_02/timestamps.txt
    raw_data/<date>/<drive>/velodyne_points/data/<frame>.bin           float32 x, y, z, reflectance
    raw_data/<date>/<drive>/velodyne_points/timestamps{,_start,_end}.txt
    raw_data/<date>/<drive>/oxts/data/<frame>.txt                      30 fields, dataformat.txt
    raw_data/<date>/<drive>/oxts/{timestamps.txt,dataformat.txt}
    satmap/<date>/<drive>/<frame>.png        1280 x 1280 satellite patch around the frame's GPS
    train_files.txt val_files.txt test1_files.txt test2_files.txt  (KITTI-CVL / HighlyAccurate)
    tiles/<z>/<x>/<y>.png                    XYZ satellite tiles (512 px: scale 2)
    truth/<z>/<x>/<y>_class.png              uint8 class id of the top surface (world.json)
    truth/<z>/<x>/<y>_height.png             uint16 cm above truth_alt0_m (0 = nothing)
    gt_poses/<drive>.txt                     KITTI odometry lines: T_cam2enu of image_02
    world.json                               generator, configs, frames, conventions

Conventions (also written to ``world.json``):

* Times: a drive's world clock ``t`` (s) becomes the KITTI timestamp
  ``<YYYY-MM-DD> 10:00:00 + t`` with nanoseconds (``2030-01-11 10:00:12.300000000``); the date
  of a town is ``2030_01_<DD>`` with ``DD = 1 + (seed + 7 * style_index) % 28`` (style index in
  ``TOWN_STYLES``: downtown 0, suburb 1, rural 2), so two towns of one style whose seeds differ
  by 1000 never share a date. No wall-clock time is written anywhere.
* Satmap centre: with ``(px, py) = latlon_to_pixel(lat, lon, zoom, scale)`` of the frame's OXTS
  packet (continuous global pixels: pixel ``i`` covers ``[i, i + 1)``), the patch's top-left
  pixel is global pixel ``(floor(px - 640 + 0.5), floor(py - 640 + 0.5))``. In the pixel-centre
  convention of ``geometry/satellite.py`` (pixel (0, 0) centre at uv (0, 0)) the GPS point is at
  ``uv = (px - 0.5 - gx0, py - 0.5 - gy0)``, within half a pixel of the nominal centre
  ``c = (1280 - 1) / 2 = 639.5``, i.e. the patch is centred on the global pixel corner nearest
  to the GPS point. Parts beyond the rendered mosaic are black.
* Truth tiles: the top surface seen straight down through each pixel centre in the drives'
  world (parked cars, no moving cars, no misregistration); poles and sign plates, thinner than
  a pixel, fill every pixel they touch. Height: ``alt = truth_alt0_m + value / 100`` (m, OXTS
  ``alt`` frame: local z + ``alt0``; ``truth_alt0_m`` is shared by all towns of an export);
  ``value = 0`` where nothing was hit (class ``void``).
* Per drive: a fixed sun direction (elevation 25-60 deg, compass azimuth 100-260 deg) and a
  slowly drifting camera exposure (periods 30-60 s and 8-15 s); moving cars within 4 m of the
  ego IMU are left out of its camera and LiDAR.
* ``gt_poses``: 12 numbers per line, the row-major 3x4 of ``T_cam2enu = T_imu2enu @ T_cam2imu``
  in the town's local ENU frame (KITTI devkit scaled Mercator, origin in ``world.json``:
  ``oxts_to_poses(oxts, LocalFrame(lat0, lon0, alt0)) @ T_cam2imu`` gives the same poses).
* Test lines: ``<date>/<drive>/<frame>.png a b c`` with a, b, c fixed draws in [-1, 1]:
  longitudinal shift x 20 m, lateral shift x 20 m, yaw x 10 deg.

Every file is written atomically (temporary file, then rename) and is a pure function of the
arguments: the same world gives the same bytes.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sibcl_fg.config import to_dict
from sibcl_fg.data.calib import KittiCalib, write_kitti_calib
from sibcl_fg.geometry.geodesy import LocalFrame, latlon_to_pixel
from sibcl_fg.io import atomic_write_bytes, atomic_write_text
from sibcl_fg.synth.oxts_sim import ImuNoise, drive_to_oxts, write_oxts_dir
from sibcl_fg.synth.satellite_sim import SatMosaic
from sibcl_fg.synth.world import CLASSES, GENERATOR_VERSION, TOWN_STYLES, Cars, Town

log = logging.getLogger(__name__)

EXPORT_VERSION = "1"
SATMAP_SIZE_PX = 1280
DAY_START_S = 10 * 3600  # the world clock's t = 0 is 10:00:00 on the town's date
TEST_SHIFT_M = 20.0  # m, scale of the first two numbers of a test line
TEST_YAW_DEG = 10.0  # deg, scale of the third
SATMAP_CONVENTION = (
    "top-left global pixel = (floor(px - 640 + 0.5), floor(py - 640 + 0.5)) with (px, py) = "
    "latlon_to_pixel(lat, lon, zoom, scale) of the frame's OXTS packet (pixel i covers "
    "[i, i+1)); with pixel (0,0) centre at uv (0,0) the GPS point is at "
    "uv = (px - 0.5 - gx0, py - 0.5 - gy0), within 0.5 px of c = 639.5 = (1280 - 1) / 2"
)


# --------------------------------------------------------------------------- small writers
def png_bytes(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB (H, W, 3) uint8 image or a single-channel uint8/uint16 image."""
    img = np.ascontiguousarray(image)
    if img.ndim == 3:
        img = np.ascontiguousarray(img[..., ::-1])  # RGB -> BGR for OpenCV
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def town_date(style: str, seed: int) -> str:
    """The KITTI date folder of a town: ``2030_01_<DD>``, DD = 1 + (seed + 7 * style) % 28."""
    k = TOWN_STYLES.index(style) if style in TOWN_STYLES else 0
    return f"2030_01_{1 + (int(seed) + 7 * k) % 28:02d}"


def kitti_timestamp(date: str, t_s: float) -> str:
    """``2030-01-11 10:00:12.300000000`` for world-clock time ``t_s`` (s) on ``date``."""
    y, m, d = (int(v) for v in date.split("_"))
    total_ns = DAY_START_S * 10**9 + int(round(float(t_s) * 1e9))
    sec, ns = divmod(total_ns, 10**9)
    stamp = _dt.datetime(y, m, d) + _dt.timedelta(seconds=sec)
    return f"{stamp:%Y-%m-%d %H:%M:%S}.{ns:09d}"


def satmap_origin(
    lat: float, lon: float, zoom: int, scale: int, size: int = SATMAP_SIZE_PX
) -> tuple[int, int]:
    """Global pixel ``(gx0, gy0)`` of the top-left pixel of a satmap centred on lat/lon."""
    px, py = latlon_to_pixel(lat, lon, zoom, scale)
    h = size / 2
    return int(math.floor(float(px) - h + 0.5)), int(math.floor(float(py) - h + 0.5))


def satmap_gps_uv(
    lat: float, lon: float, zoom: int, scale: int, size: int = SATMAP_SIZE_PX
) -> tuple[float, float]:
    """Where the GPS point lies in its satmap, uv with pixel (0, 0) centre at (0, 0)."""
    gx0, gy0 = satmap_origin(lat, lon, zoom, scale, size)
    px, py = latlon_to_pixel(lat, lon, zoom, scale)
    return float(px) - 0.5 - gx0, float(py) - 0.5 - gy0


def _fmt_pose(T: np.ndarray) -> str:
    return " ".join(f"{v + 0.0:.9e}" for v in np.asarray(T, np.float64)[:3, :4].ravel())


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def config_dict(cfg: Any) -> Any:
    """A dataclass config as plain JSON data (numpy arrays as lists)."""
    return _jsonable(to_dict(cfg))


def calib_dict(calib: KittiCalib) -> dict[str, Any]:
    return _jsonable(
        {
            "P_rect_02": calib.P_rect_02,
            "R_rect_00": calib.R_rect_00,
            "image_size": list(calib.image_size),
            "R_velo2cam0": calib.R_velo2cam0,
            "t_velo2cam0": calib.t_velo2cam0,
            "R_imu2velo": calib.R_imu2velo,
            "t_imu2velo": calib.t_imu2velo,
        }
    )


# --------------------------------------------------------------------------- options, records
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


@dataclass
class DriveExport:
    folder: str  # <date>_drive_<NNNN>_sync
    name: str  # the drive generator's name
    number: int
    n_frames: int
    t_start_s: float
    t_end_s: float
    sun_dir_enu: list[float]
    frame_keys: list[str]  # "<date>/<drive>/<frame>.png"


@dataclass
class TownExport:
    role: str  # "main" or "test"
    date: str
    style: str
    seed: int
    frame: LocalFrame
    town_config: dict
    mosaic: dict
    tiles: list[list[int]]
    truth_alt0_m: float
    drives: list[DriveExport]

    def summary(self) -> dict[str, Any]:
        f = self.frame
        return {
            "role": self.role,
            "date": self.date,
            "style": self.style,
            "seed": self.seed,
            "config": self.town_config,
            "local_frame": {
                "lat0_deg": f.lat0,
                "lon0_deg": f.lon0,
                "alt0_m": f.alt0,
                "mercator_scale": f.scale,
            },
            "mosaic": self.mosaic,
            "tiles": self.tiles,
            "drives": [
                {
                    "folder": d.folder,
                    "name": d.name,
                    "number": d.number,
                    "frames": d.n_frames,
                    "t_start_s": d.t_start_s,
                    "t_end_s": d.t_end_s,
                    "sun_dir_enu": d.sun_dir_enu,
                }
                for d in self.drives
            ],
        }


def truth_alt0(sats: Sequence[SatMosaic]) -> float:
    """Integer-metre altitude 1 m below the lowest top surface of the mosaics."""
    lows = [float(np.nanmin(s.alt_m)) for s in sats if np.isfinite(s.alt_m).any()]
    return float(math.floor(min(lows)) - 1.0) if lows else 0.0


def encode_height_cm(alt_m: np.ndarray, alt0_m: float) -> np.ndarray:
    """uint16 centimetres above ``alt0_m``; 0 where ``alt_m`` is NaN (no surface)."""
    v = np.round((np.asarray(alt_m, np.float64) - alt0_m) * 100.0)
    v = np.where(np.isfinite(v), np.clip(v, 1, 65535), 0)
    return v.astype(np.uint16)


def decode_height_cm(value: np.ndarray, alt0_m: float) -> np.ndarray:
    """Inverse of :func:`encode_height_cm` (NaN where the value is 0)."""
    v = np.asarray(value, np.float64)
    return np.where(v > 0, alt0_m + v / 100.0, np.nan)


def write_tiles(out_root: Path, sat: SatMosaic, alt0_m: float) -> list[list[int]]:
    """Satellite and truth XYZ tiles of a mosaic; returns ``[[z, x, y], ...]``."""
    z = sat.zoom
    out = []
    for x, y in sat.tiles():
        img, cls, alt = sat.tile(x, y)
        base = Path(out_root)
        atomic_write_bytes(base / "tiles" / str(z) / str(x) / f"{y}.png", png_bytes(img))
        atomic_write_bytes(base / "truth" / str(z) / str(x) / f"{y}_class.png", png_bytes(cls))
        atomic_write_bytes(
            base / "truth" / str(z) / str(x) / f"{y}_height.png",
            png_bytes(encode_height_cm(alt, alt0_m)),
        )
        out.append([int(z), int(x), int(y)])
    return out


# --------------------------------------------------------------------------- the per-frame work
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
    from sibcl_fg.synth.camera_sim import render_camera
    from sibcl_fg.synth.lidar_sim import LidarConfig, simulate_scan
    from sibcl_fg.synth.scene import SceneCaster

    out_root = Path(out_root)
    opts = options or ExportOptions()
    lidar_cfg = opts.lidar if opts.lidar is not None else LidarConfig()
    alt0 = truth_alt0([sat]) if truth_alt0_m is None else float(truth_alt0_m)
    caster = caster if caster is not None else SceneCaster(town)
    seed = int(town.config.seed)
    date_dir = out_root / "raw_data" / date
    write_kitti_calib(calib, date_dir)
    tiles = write_tiles(out_root, sat, alt0) if opts.write_tiles else []

    K = calib.K
    size = tuple(int(v) for v in calib.image_size)
    T_cam2imu = calib.T_cam2imu
    T_velo2imu = calib.T_velo2imu
    records = []
    for d_idx, drive in enumerate(drives):
        number = first_drive_number + d_idx
        folder = f"{date}_drive_{number:04d}_sync"
        ddir = date_dir / folder
        times = np.asarray(drive.timestamps_s, np.float64)
        n = len(times)
        sun, look = _drive_look(np.random.default_rng([seed, 105, number]), opts)
        oxts = drive_to_oxts(
            drive,
            frame,
            np.random.default_rng([seed, 104, number]),
            gps_noise_m=opts.gps_noise_m,
            imu_noise=opts.imu_noise,
        )
        stamps = [kitti_timestamp(date, t) for t in times]
        write_oxts_dir(ddir / "oxts", oxts, stamps)
        T_imu = np.asarray(drive.T_imu2enu, np.float64).reshape(n, 4, 4)
        poses_txt = "".join(_fmt_pose(T @ T_cam2imu) + "\n" for T in T_imu)
        atomic_write_text(out_root / "gt_poses" / f"{folder}.txt", poses_txt)

        def pose_velo_at(ts: np.ndarray, drive: Any = drive) -> np.ndarray:
            return np.asarray(drive.pose_at(np.asarray(ts, np.float64)), np.float64) @ T_velo2imu

        def dyn_at(tt: float, drive: Any = drive) -> Cars:
            return moving_cars_at(town, drive, tt, opts.ego_clearance_m)

        keys, t_starts, t_ends = [], [], []
        for i, t in enumerate(times):
            name = f"{i:010d}"
            image, _ = render_camera(
                caster,
                town,
                T_imu[i] @ T_cam2imu,
                K,
                size,
                sun_dir_enu=sun,
                exposure=_exposure(look, float(t)),
                rng=np.random.default_rng([seed, 102, number, i]),
                dynamic=dyn_at(float(t)),
                max_range=opts.camera_max_range_m,
            )
            atomic_write_bytes(ddir / "image_02" / "data" / f"{name}.png", png_bytes(image))
            scan = simulate_scan(
                caster,
                town,
                pose_velo_at,
                float(t),
                lidar_cfg,
                np.random.default_rng([seed, 103, number, i]),
                dynamic_at=dyn_at,
            )
            pts = np.ascontiguousarray(scan.points, dtype="<f4")
            atomic_write_bytes(ddir / "velodyne_points" / "data" / f"{name}.bin", pts.tobytes())
            t_starts.append(kitti_timestamp(date, scan.t_start))
            t_ends.append(kitti_timestamp(date, scan.t_end))
            gx0, gy0 = satmap_origin(oxts[i, 0], oxts[i, 1], sat.zoom, sat.scale)
            patch, _, _ = sat.crop(gx0, gy0, SATMAP_SIZE_PX, SATMAP_SIZE_PX)
            atomic_write_bytes(
                out_root / "satmap" / date / folder / f"{name}.png", png_bytes(patch)
            )
            keys.append(f"{date}/{folder}/{name}.png")
            if progress is not None:
                progress(1)
        lines = "".join(f"{s}\n" for s in stamps)
        atomic_write_text(ddir / "image_02" / "timestamps.txt", lines)
        atomic_write_text(ddir / "velodyne_points" / "timestamps.txt", lines)
        atomic_write_text(
            ddir / "velodyne_points" / "timestamps_start.txt", "".join(f"{s}\n" for s in t_starts)
        )
        atomic_write_text(
            ddir / "velodyne_points" / "timestamps_end.txt", "".join(f"{s}\n" for s in t_ends)
        )
        records.append(
            DriveExport(
                folder=folder,
                name=str(getattr(drive, "name", folder)),
                number=number,
                n_frames=n,
                t_start_s=float(times[0]) if n else 0.0,
                t_end_s=float(times[-1]) if n else 0.0,
                sun_dir_enu=[float(v) for v in sun],
                frame_keys=keys,
            )
        )
    h, w = sat.shape
    return TownExport(
        role=role,
        date=date,
        style=str(town.config.style),
        seed=seed,
        frame=frame,
        town_config=config_dict(town.config),
        mosaic={
            "px0": sat.px0,
            "py0": sat.py0,
            "width": w,
            "height": h,
            "zoom": sat.zoom,
            "scale": sat.scale,
        },  # fmt: skip
        tiles=tiles,
        truth_alt0_m=alt0,
        drives=records,
    )


# --------------------------------------------------------------------------- splits, world.json
def make_splits(towns: Sequence[TownExport]) -> dict[str, list[str]]:
    """Main town: every drive but the last -> train (every 10th of those frames -> val), the
    last -> test1; test towns -> test2."""
    train: list[str] = []
    test1: list[str] = []
    test2: list[str] = []
    for te in towns:
        if te.role == "test":
            for d in te.drives:
                test2 += d.frame_keys
            continue
        for d in te.drives[:-1]:
            train += d.frame_keys
        if te.drives:
            test1 += te.drives[-1].frame_keys
    val = [k for i, k in enumerate(train) if i % 10 == 9]
    train = [k for i, k in enumerate(train) if i % 10 != 9]
    return {"train": train, "val": val, "test1": test1, "test2": test2}


def write_split_files(out_root: str | Path, splits: dict[str, list[str]], seed: int) -> None:
    """``{train,val,test1,test2}_files.txt``; test lines carry three fixed draws in [-1, 1]."""
    out_root = Path(out_root)
    rng = np.random.default_rng([int(seed), 106])
    for name in ("train", "val", "test1", "test2"):
        keys = splits.get(name, [])
        if name.startswith("test"):
            offs = rng.uniform(-1.0, 1.0, (len(keys), 3))
            text = "".join(
                f"{k} {a + 0.0:.6f} {b + 0.0:.6f} {c + 0.0:.6f}\n"
                for k, (a, b, c) in zip(keys, offs, strict=True)
            )
        else:
            text = "".join(f"{k}\n" for k in keys)
        atomic_write_text(out_root / f"{name}_files.txt", text)


def write_world(
    out_root: str | Path,
    towns: Sequence[TownExport],
    config: dict[str, Any],
    seed: int,
) -> dict[str, Any]:
    """Split files and ``world.json`` of an export; returns the JSON document."""
    from sibcl_fg import __version__

    out_root = Path(out_root)
    splits = make_splits(towns)
    write_split_files(out_root, splits, seed)
    alt0s = {t.truth_alt0_m for t in towns}
    if len(alt0s) > 1:
        raise ValueError(f"towns of one export must share truth_alt0_m, got {sorted(alt0s)}")
    doc = {
        "generator": "sibcl_fg.synth",
        "generator_version": GENERATOR_VERSION,
        "export_version": EXPORT_VERSION,
        "package_version": __version__,
        "seed": int(seed),
        "config": _jsonable(config),
        "classes": dict(CLASSES),
        "towns": [t.summary() for t in towns],
        "truth_alt0_m": towns[0].truth_alt0_m if towns else 0.0,
        "truth": {
            "class_png": "truth/{z}/{x}/{y}_class.png: uint8 class id (classes) of the top "
            "surface seen straight down through each pixel centre, the drives' world (parked "
            "cars, no moving cars, no misregistration); poles and sign plates, thinner than a "
            "pixel, are written into every pixel they touch",
            "height_png": "truth/{z}/{x}/{y}_height.png: uint16 v, altitude = truth_alt0_m + "
            "v / 100 m in the OXTS alt frame (local z + alt0); v = 0: no surface",
        },
        "satellite": {
            "tiles": "tiles/{z}/{x}/{y}.png: XYZ tiles, 256 * scale px, RGB",
            "satmap": "satmap/<date>/<drive>/<frame>.png: 1280 x 1280 px at the tiles' zoom, scale",
            "satmap_size_px": SATMAP_SIZE_PX,
            "satmap_centre": SATMAP_CONVENTION,
            "satmap_centre_uv": (SATMAP_SIZE_PX - 1) / 2,
        },
        "gt_poses": "gt_poses/<drive>.txt: per frame the 12 numbers (row-major 3x4) of "
        "T_cam2enu, the image_02 camera pose in the town's local ENU frame (x east, y north, "
        "z up: KITTI devkit scaled Mercator at local_frame, z = alt - alt0_m)",
        "timestamps": f"<date> {DAY_START_S // 3600:02d}:00:00 + world-clock t (s); date "
        "2030_01_<DD>, DD = 1 + (seed + 7 * style_index) % 28, style_index in "
        f"{list(TOWN_STYLES)}",
        "splits": {
            "train": "main town, every drive but the last, minus val",
            "val": "every 10th frame (index % 10 == 9) of the main town's train drives",
            "test1": "main town, last drive",
            "test2": "test town (another area), all drives",
            "test_line": "<date>/<drive>/<frame>.png a b c; a: longitudinal shift / 20 m, b: "
            "lateral shift / 20 m, c: yaw / 10 deg, fixed draws in [-1, 1]",
            "counts": {k: len(v) for k, v in splits.items()},
        },
    }
    atomic_write_text(out_root / "world.json", json.dumps(doc, indent=2) + "\n")
    return doc


# --------------------------------------------------------------------------- the whole pipeline
def second_town_origin(main: Any, size_m: float, margin_m: float) -> tuple[float, float]:
    """Origin (lat, lon) of the test town: east of the main town, beyond both extents."""
    frame = LocalFrame(main.origin_lat, main.origin_lon, main.origin_alt)
    dx = 2.0 * (size_m + 2.0 * margin_m) + 500.0
    lat, lon, _ = frame.to_latlon(np.array([dx, 0.0, 0.0]))
    return round(float(lat), 6), round(float(lon), 6)


def synthesize(
    out_root: str | Path,
    style: str = "suburb",
    seed: int = 0,
    n_drives: int = 2,
    frames: int = 300,
    size_m: float = 500.0,
    test_style: str | None = None,
    margin_m: float | None = None,
    satellite: Any = None,
    options: ExportOptions | None = None,
    calib: KittiCalib | None = None,
    progress: Callable[[int], None] | None = None,
    on_total: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Generate and export a world: the main town (train / val / test1) and optionally a test
    town of ``test_style`` with seed ``seed + 1000`` (test2). ``frames`` per drive. Returns the
    ``world.json`` document. ``on_total(n)`` is told the number of frames before the first one.

    ``out_root`` holds the marker file ``INCOMPLETE`` (:mod:`sibcl_fg.outputs`) from the start
    until the last file is written, so a killed or failed run leaves a folder that readers
    refuse.
    """
    from dataclasses import replace

    from sibcl_fg.io import mark_complete, mark_incomplete
    from sibcl_fg.synth.drives import DriveConfig, generate_drives
    from sibcl_fg.synth.lidar_sim import LidarConfig
    from sibcl_fg.synth.satellite_sim import SatelliteConfig, render_satellite
    from sibcl_fg.synth.scene import SceneCaster
    from sibcl_fg.synth.town import generate_town
    from sibcl_fg.synth.world import TownConfig

    out_root = Path(out_root)
    mark_incomplete(out_root, "sibcl-fg synth")
    opts = options or ExportOptions()
    if opts.lidar is None:
        opts = replace(opts, lidar=LidarConfig())
    calib = calib or KittiCalib()
    sat_base = satellite or SatelliteConfig()
    extra = {} if margin_m is None else {"margin_m": float(margin_m)}
    main_cfg = TownConfig(style=style, seed=int(seed), size_m=float(size_m), **extra)  # type: ignore[arg-type]
    specs = [("main", main_cfg, n_drives)]
    if test_style:
        lat, lon = second_town_origin(main_cfg, main_cfg.size_m, getattr(main_cfg, "margin_m", 0.0))
        test_cfg = replace(main_cfg, style=test_style, seed=int(seed) + 1000, origin_lat=lat,
                           origin_lon=lon)  # fmt: skip
        specs.append(("test", test_cfg, n_drives))
    drive_cfg = DriveConfig(n_frames=int(frames), seed=int(seed))
    built = []
    for role, tcfg, nd in specs:
        log.info("generating %s town (%s, seed %d)", role, tcfg.style, tcfg.seed)
        town = generate_town(tcfg)
        frame = LocalFrame(tcfg.origin_lat, tcfg.origin_lon, tcfg.origin_alt)
        drives = generate_drives(town, nd, drive_cfg)
        caster = SceneCaster(town)
        sat_cfg = replace(sat_base, seed=int(tcfg.seed))
        log.info("rendering the satellite mosaic of the %s town", role)
        sat = render_satellite(
            town, frame, sat_cfg, np.random.default_rng([int(tcfg.seed), 200]), caster
        )
        built.append((role, town, frame, drives, caster, sat, sat_cfg))
    dates = [town_date(b[1].config.style, b[1].config.seed) for b in built]
    if len(set(dates)) != len(dates):
        raise ValueError(f"towns would share a date folder: {dates}")
    alt0 = truth_alt0([b[5] for b in built])
    if on_total is not None:
        on_total(sum(len(d.timestamps_s) for b in built for d in b[3]))
    exports = []
    for (role, town, frame, drives, caster, sat, _), date in zip(built, dates, strict=True):
        exports.append(
            export_town(out_root, town, drives, frame, calib, sat, date, role=role,
                        options=opts, truth_alt0_m=alt0, caster=caster, progress=progress)
        )  # fmt: skip
    config = {
        "command": {
            "style": style,
            "seed": int(seed),
            "drives": int(n_drives),
            "frames": int(frames),
            "size_m": float(size_m),
            "test_style": test_style,
            "margin_m": margin_m,
        },  # fmt: skip
        "towns": [config_dict(b[1].config) for b in built],
        "drives": config_dict(drive_cfg),
        "satellite": [config_dict(b[6]) for b in built],
        "sensors": {"calib": calib_dict(calib), "export": config_dict(opts)},
    }
    doc = write_world(out_root, exports, config, int(seed))
    mark_complete(out_root)
    return doc

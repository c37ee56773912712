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

:func:`synthesize` runs the whole pipeline; :mod:`~sibcl_fg.synth.town_export` writes one
town, :mod:`~sibcl_fg.synth.world_doc` the split files and ``world.json``,
:mod:`~sibcl_fg.synth.kitti_files` the small writers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.data.calib import KittiCalib
from sibcl_fg.geometry.geodesy import LocalFrame
from sibcl_fg.synth.kitti_files import (
    DAY_START_S,
    SATMAP_CONVENTION,
    SATMAP_SIZE_PX,
    calib_dict,
    config_dict,
    decode_height_cm,
    encode_height_cm,
    kitti_timestamp,
    png_bytes,
    satmap_gps_uv,
    satmap_origin,
    town_date,
    truth_alt0,
    write_tiles,
)
from sibcl_fg.synth.satellite_sim import SatMosaic
from sibcl_fg.synth.town_export import ExportOptions, export_town, moving_cars_at
from sibcl_fg.synth.world import Town
from sibcl_fg.synth.world_doc import (
    EXPORT_VERSION,
    TEST_SHIFT_M,
    TEST_YAW_DEG,
    DriveExport,
    TownExport,
    make_splits,
    write_split_files,
    write_world,
)

__all__ = [
    "DAY_START_S",
    "EXPORT_VERSION",
    "SATMAP_CONVENTION",
    "SATMAP_SIZE_PX",
    "TEST_SHIFT_M",
    "TEST_YAW_DEG",
    "DriveExport",
    "ExportOptions",
    "TownExport",
    "calib_dict",
    "config_dict",
    "decode_height_cm",
    "encode_height_cm",
    "export_town",
    "kitti_timestamp",
    "make_splits",
    "moving_cars_at",
    "png_bytes",
    "satmap_gps_uv",
    "satmap_origin",
    "second_town_origin",
    "synthesize",
    "town_date",
    "truth_alt0",
    "write_split_files",
    "write_tiles",
    "write_world",
]

log = logging.getLogger(__name__)


def second_town_origin(main: Any, size_m: float, margin_m: float) -> tuple[float, float]:
    """Origin (lat, lon) of the test town: east of the main town, beyond both extents."""
    frame = LocalFrame(main.origin_lat, main.origin_lon, main.origin_alt)
    dx = 2.0 * (size_m + 2.0 * margin_m) + 500.0
    lat, lon, _ = frame.to_latlon(np.array([dx, 0.0, 0.0]))
    return round(float(lat), 6), round(float(lon), 6)


# --------------------------------------------------------------------------- the whole pipeline
@dataclass
class _BuiltTown:
    """A generated town with what its export needs."""

    role: str  # "main" or "test"
    town: Town
    frame: LocalFrame
    drives: list[Any]  # drives.Drive
    caster: Any  # scene.SceneCaster
    sat: SatMosaic
    sat_cfg: Any  # satellite_sim.SatelliteConfig


def _town_specs(
    style: str,
    seed: int,
    size_m: float,
    margin_m: float | None,
    test_style: str | None,
    n_drives: int,
) -> list[tuple[str, Any, int]]:
    """(role, TownConfig, number of drives) of the main town and the optional test town."""
    from dataclasses import replace

    from sibcl_fg.synth.world import TownConfig

    extra = {} if margin_m is None else {"margin_m": float(margin_m)}
    main_cfg = TownConfig(style=style, seed=int(seed), size_m=float(size_m), **extra)  # type: ignore[arg-type]
    specs = [("main", main_cfg, n_drives)]
    if test_style:
        lat, lon = second_town_origin(main_cfg, main_cfg.size_m, getattr(main_cfg, "margin_m", 0.0))
        test_cfg = replace(main_cfg, style=test_style, seed=int(seed) + 1000, origin_lat=lat,
                           origin_lon=lon)  # fmt: skip
        specs.append(("test", test_cfg, n_drives))
    return specs


def _build_town(role: str, tcfg: Any, n_drives: int, drive_cfg: Any, sat_base: Any) -> _BuiltTown:
    """Generate a town, its drives, its ray caster and its satellite mosaic."""
    from dataclasses import replace

    from sibcl_fg.synth.drives import generate_drives
    from sibcl_fg.synth.satellite_sim import render_satellite
    from sibcl_fg.synth.scene import SceneCaster
    from sibcl_fg.synth.town import generate_town

    log.info("generating %s town (%s, seed %d)", role, tcfg.style, tcfg.seed)
    town = generate_town(tcfg)
    frame = LocalFrame(tcfg.origin_lat, tcfg.origin_lon, tcfg.origin_alt)
    drives = generate_drives(town, n_drives, drive_cfg)
    caster = SceneCaster(town)
    sat_cfg = replace(sat_base, seed=int(tcfg.seed))
    log.info("rendering the satellite mosaic of the %s town", role)
    sat = render_satellite(
        town, frame, sat_cfg, np.random.default_rng([int(tcfg.seed), 200]), caster
    )
    return _BuiltTown(role, town, frame, drives, caster, sat, sat_cfg)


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

    ``out_root`` holds the marker file ``INCOMPLETE`` (:mod:`sibcl_fg.io`) from the start
    until the last file is written, so a killed or failed run leaves a folder that readers
    refuse.
    """
    from dataclasses import replace

    from sibcl_fg.io import mark_complete, mark_incomplete
    from sibcl_fg.synth.drives import DriveConfig
    from sibcl_fg.synth.lidar_sim import LidarConfig
    from sibcl_fg.synth.satellite_sim import SatelliteConfig

    out_root = Path(out_root)
    mark_incomplete(out_root, "sibcl-fg synth")
    opts = options or ExportOptions()
    if opts.lidar is None:
        opts = replace(opts, lidar=LidarConfig())
    calib = calib or KittiCalib()
    sat_base = satellite or SatelliteConfig()
    specs = _town_specs(style, seed, size_m, margin_m, test_style, n_drives)
    drive_cfg = DriveConfig(n_frames=int(frames), seed=int(seed))
    built = [_build_town(role, tcfg, nd, drive_cfg, sat_base) for role, tcfg, nd in specs]
    dates = [town_date(b.town.config.style, b.town.config.seed) for b in built]
    if len(set(dates)) != len(dates):
        raise ValueError(f"towns would share a date folder: {dates}")
    alt0 = truth_alt0([b.sat for b in built])
    if on_total is not None:
        on_total(sum(len(d.timestamps_s) for b in built for d in b.drives))
    exports = []
    for b, date in zip(built, dates, strict=True):
        exports.append(
            export_town(out_root, b.town, b.drives, b.frame, calib, b.sat, date, role=b.role,
                        options=opts, truth_alt0_m=alt0, caster=b.caster, progress=progress)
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
        "towns": [config_dict(b.town.config) for b in built],
        "drives": config_dict(drive_cfg),
        "satellite": [config_dict(b.sat_cfg) for b in built],
        "sensors": {"calib": calib_dict(calib), "export": config_dict(opts)},
    }
    doc = write_world(out_root, exports, config, int(seed))
    mark_complete(out_root)
    return doc

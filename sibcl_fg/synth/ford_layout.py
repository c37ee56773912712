"""Write a synthetic drive as a Ford Multi-AV Seasonal log in the layout SIBCL's Ford loader reads.

SIBCL (ICRA 2023) evaluates on FordAV-CVL: the Ford Multi-AV Seasonal logs
``2017-08-04-V2-Log4`` (train), ``2017-07-24-V2-Log4`` (val) and ``2017-10-26-V2-Log4`` (test),
the front-left camera, 3D points taken from Ford's prior 3D map (not the raw LiDAR) and Google
static-map satellite images. :func:`write_ford_fixture` writes one such log from the synthetic
world, so that :mod:`sibcl_fg.data.ford` can be tested without the real data::

    <out_root>/
      V2/                                          calibration (Ford's Calibration-V2.tar.gz)
        cameraFrontLeftIntrinsics.yaml             ROS camera_info: height, width, K, D, R, P
        cameraFrontLeft_body.yaml                  ROS transform: camera -> body
      <log>/                                       e.g. 2017-10-26-V2-Log4
        <log>-FL/<stamp>.png                       front-left camera, RGB
        pcd/<stamp>.pcd                            map points of the frame, camera frame
        info_files/
          <log>-FL-names.txt                       a header line, then one <stamp>.png a line
          groundview_gps.npy                       (N, 3) float64: lat, lon (deg), alt (m)
          groundview_yaws_pose_gt.npy              (N,) float64 deg, heading (NED)
          groundview_pitchs_pose_gt.npy            (N,) float64 deg, pitch (NED)
          groundview_rolls_pose_gt.npy             (N,) float64 deg, roll (NED)
          groundview_satellite_pair.npy            (N,) int64: index of the frame's satellite
          satellite_gps_center.npy                 (K, 3) float64: lat, lon, alt of the centres
        Satellite_Images_18/
          satellite_<k>_lat_<lat>_long_<lon>_zoom_18_size_640x640_scale_2.png   1280 x 1280 RGB
      ford_fixture.json                            the fixture's own truth (not a Ford file)

Conventions (those of SIBCL's ``pixloc/pixlib/datasets/ford.py`` and of the Ford data):

* ``<stamp>``: the frame time in integer microseconds since the POSIX epoch (16 digits); the
  synthetic world clock ``t`` (s) is placed at ``<log date> 10:00:00 UTC + t``.
* Body frame: x forward, y right, z down (FRD), origin at the GPS/IMU point (the synthetic
  world's IMU, 0.93 m above the road). ``groundview_gps`` is the body origin; the attitude is
  the ZYX Euler angles of ``R_body2ned`` (NED: x north, y east, z down): heading clockwise from
  north, pitch positive nose up, roll positive right side down, all in degrees. From the
  synthetic OXTS angles (ENU, x forward / y left / z up): ``heading = 90 deg - yaw``,
  ``pitch = -pitch_oxts``, ``roll = roll_oxts``.
* ``cameraFrontLeft_body.yaml``: ``transform.translation {x, y, z}`` (m) and
  ``transform.rotation {x, y, z, w}`` (unit quaternion) of ``T_cam2body``: a point in the
  camera's optical frame (x right, y down, z forward) maps to the body frame as
  ``p_body = R(q) p_cam + t`` (SIBCL builds ``FL_relPose_body`` from it and composes
  ``body2ned @ FL_relPose_body``).
* ``cameraFrontLeftIntrinsics.yaml``: ``K`` (9 numbers, row-major) for images of ``width`` x
  ``height`` px, pixel-centre convention of OpenCV / ROS (pixel (0, 0) centre at uv (0, 0)). The
  real camera is 1656 x 860 (SIBCL's ``query_ori_size``); the fixture writes that size scaled by
  ``image_scale`` (documented in the yaml's ``width`` / ``height``, with K scaled alike).
* Map points (``pcd/<stamp>.pcd``, PCD v0.7, ``DATA binary``, fields ``x y z`` float32 and
  ``label`` uint32 = the synthetic class id): SIBCL reads them with Open3D and uses them as
  camera-frame coordinates directly (``points_type = 0``). The fixture's "prior 3D map" is a
  ray-cast survey of the static world (parked cars included, no traffic) from a roof scanner
  (1.73 m above the road) every ``map_step_m`` along the drive, extended ``map_extend_s``
  before and after the frames, voxel-thinned to ``map_voxel_m``. A frame keeps the map points
  in front of the camera (z > 0.5 m), within ``points_range_m`` and inside the image that are
  not hidden behind a nearer surface, traffic included (``occlusion_filter``: a ray from the
  camera centre to each point meets nothing clearly nearer).
* Satellite images: Google static maps ``center=<lat>,<lon>&zoom=18&size=640x640&scale=2``
  (SIBCL's ``downloading_satellite_images.py``), i.e. 1280 x 1280 px centred on the named
  lat/lon, north up, ``gamma = 156543.03392 cos(lat) / 2**18 / 2`` m per pixel (0.2208 m at
  42.30 N). Here each centre is a frame's GPS position (every ``sat_every`` frames) moved by up
  to ``sat_jitter_m`` and snapped to a global Web Mercator pixel corner, so the named lat/lon
  is exactly the corner between pixels 639 and 640 (uv = (639.5, 639.5) in the pixel-centre
  convention). The image is cut from the synthetic satellite mosaic; beyond it, black. A frame
  is paired (``groundview_satellite_pair``) with the nearest centre.

Every file is written atomically and is a pure function of the arguments (same bytes each run).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from sibcl_fg.data.ford import FORD_IMAGE_SIZE, FORD_LOGS
from sibcl_fg.geometry.geodesy import (
    LocalFrame,
    latlon_to_pixel,
    pixel_to_latlon,
    poses_to_oxts_latlon,
)
from sibcl_fg.io import atomic_write_bytes, atomic_write_text
from sibcl_fg.synth.export import moving_cars_at, png_bytes
from sibcl_fg.synth.ford_format import (
    FORD_K,
    LIDAR_ABOVE_IMU_M,
    SAT_SCALE,
    SAT_SIZE_PX,
    SAT_ZOOM,
    T_FRD2FLU,
    default_cam2body,
    ford_frame,
    log_date_posix,
    matrix_to_quaternion,
    npy_bytes,
    pcd_bytes,
    satellite_image_name,
)
from sibcl_fg.synth.satellite_sim import SatMosaic
from sibcl_fg.synth.world import Town

__all__ = [
    "FordFixture",
    "FordFixtureOptions",
    "ford_frame",
    "pcd_bytes",
    "survey_map",
    "write_ford_fixture",
]


# --------------------------------------------------------------------------- options, result
@dataclass
class FordFixtureOptions:
    """How the fixture is written. Physical fields carry their unit."""

    log_id: str = FORD_LOGS["test"]
    image_scale: float = 0.25  # the written images are FORD_IMAGE_SIZE x this (1.0: full size)
    names_header: str = "FL image names: <timestamp_us>.png, one a line"
    points_range_m: float = 50.0  # m, map points kept around the camera
    occlusion_filter: bool = True  # drop map points hidden from the camera (ray cast)
    map_step_m: float = 2.0  # m, survey viewpoints along the drive
    map_extend_s: float = 3.0  # s, survey before the first and after the last frame
    map_voxel_m: float = 0.2  # m, voxel thinning of the survey
    map_az_step_deg: float = 0.5
    map_elev_deg: tuple[float, float, float] = (-25.0, 15.0, 1.0)  # min, max, step
    map_max_range_m: float = 80.0
    map_noise_m: float = 0.01  # m, 1-sigma isotropic noise of the map points
    sat_every: int = 2  # a satellite image centred near every k-th frame
    sat_jitter_m: float = 5.0  # m, uniform offset of each centre from its frame (E and N)
    sun_dir_enu: tuple[float, float, float] = (0.35, -0.55, 0.76)
    ego_clearance_m: float = 4.0  # moving cars closer than this to the ego IMU are left out
    seed: int = 0


@dataclass
class FordFixture:
    """What :func:`write_ford_fixture` wrote, with the truth behind it (also ford_fixture.json)."""

    root: Path
    log_id: str
    names: list[str]  # "<stamp>.png" per frame
    T_imu2enu: np.ndarray  # (N, 4, 4) true FLU IMU poses in the town's local frame
    T_cam2body: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3) of the written images
    image_size: tuple[int, int]  # (w, h) px
    gps: np.ndarray  # (N, 3) lat, lon, alt
    rpy_ned_deg: np.ndarray  # (N, 3) roll, pitch, heading
    sat_centers: np.ndarray  # (K, 3) lat, lon, alt
    sat_names: list[str]
    sat_origin_px: np.ndarray  # (K, 2) int, global pixel of each image's top-left pixel
    pair: np.ndarray  # (N,) int
    n_points: list[int]  # map points written per frame
    frame: LocalFrame = field(repr=False, default_factory=ford_frame)

    @property
    def log_dir(self) -> Path:
        return self.root / self.log_id

    @property
    def T_cam2imu(self) -> np.ndarray:
        """Camera -> FLU IMU: ``T_FRD2FLU @ T_cam2body``."""
        return T_FRD2FLU @ self.T_cam2body


# --------------------------------------------------------------------------- the survey map
def survey_map(
    caster: Any, viewpoints: np.ndarray, opts: FordFixtureOptions, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast point map: ``(xyz (M, 3) ENU, class_id (M,))`` from scanner poses (V, 4, 4)."""
    az = np.deg2rad(np.arange(0.0, 360.0, opts.map_az_step_deg))
    lo, hi, step = opts.map_elev_deg
    el = np.deg2rad(np.arange(lo, hi + 1e-9, step))
    d = np.stack(
        [
            (np.cos(el)[None] * np.cos(az)[:, None]).ravel(),
            (np.cos(el)[None] * np.sin(az)[:, None]).ravel(),
            np.broadcast_to(np.sin(el)[None], (len(az), len(el))).ravel(),
        ],
        -1,
    )
    V = np.asarray(viewpoints, np.float64).reshape(-1, 4, 4)
    dirs = np.einsum("vij,nj->vni", V[:, :3, :3], d).reshape(-1, 3)
    orig = np.repeat(V[:, :3, 3], len(d), axis=0)
    hits = caster.cast(orig, dirs, max_range=opts.map_max_range_m, dynamic=None)
    ok = np.isfinite(hits.t)
    xyz = hits.xyz[ok]
    cls = hits.class_id[ok].astype(np.uint32)
    xyz = xyz + rng.standard_normal(xyz.shape) * opts.map_noise_m
    key = np.floor(xyz / opts.map_voxel_m).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    return xyz[first], cls[first]


def _survey_viewpoints(drive: Any, opts: FordFixtureOptions, n_frames: int) -> np.ndarray:
    ts = np.asarray(drive.timestamps_s, np.float64)[:n_frames]
    t = np.linspace(ts[0] - opts.map_extend_s, ts[-1] + opts.map_extend_s, 2001)
    T = np.asarray(drive.pose_at(t), np.float64).reshape(-1, 4, 4)
    xy = T[:, :2, 3]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    keep = np.searchsorted(arc, np.arange(0.0, arc[-1] + 1e-9, opts.map_step_m))
    T = T[np.clip(keep, 0, len(T) - 1)]
    lift = np.eye(4)
    lift[2, 3] = LIDAR_ABOVE_IMU_M
    return T @ lift


def _visible(
    p_cam: np.ndarray,
    p_enu: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    caster: Any,
    origin: np.ndarray,
    dynamic: Any,
    opts: FordFixtureOptions,
) -> np.ndarray:
    """(M,) bool: in front of the camera, in range, inside the image and (``occlusion_filter``)
    the first surface a ray from the camera centre meets (with the frame's traffic)."""
    w, h = size
    z = p_cam[:, 2]
    keep = (z > 0.5) & (np.linalg.norm(p_cam, axis=1) <= opts.points_range_m)
    zs = np.maximum(z, 1e-9)
    u = p_cam[:, 0] / zs * K[0, 0] + K[0, 2]
    v = p_cam[:, 1] / zs * K[1, 1] + K[1, 2]
    keep &= (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    if opts.occlusion_filter:
        idx = np.flatnonzero(keep)
        d = p_enu[idx] - origin
        r = np.linalg.norm(d, axis=1)
        hits = caster.cast(origin[None], d, max_range=r.max() + 5.0 if len(r) else 1.0,
                           dynamic=dynamic)  # fmt: skip
        t = np.where(np.isfinite(hits.t), hits.t, np.inf)
        # the point is the first surface on its ray: nothing clearly nearer; noisy points at
        # grazing incidence are met early along the ray but lie on the surface that was hit
        off_plane = np.abs(np.einsum("ij,ij->i", p_enu[idx] - np.nan_to_num(hits.xyz),
                                     hits.normal.astype(np.float64)))  # fmt: skip
        ok = (t >= r - (0.1 + 0.005 * r)) | ((off_plane < 4 * opts.map_noise_m + 0.01)
                                             & (t >= r - 2.0))  # fmt: skip
        keep[idx] = ok
    return keep


# --------------------------------------------------------------------------- the writer
class _SatImages(NamedTuple):
    """The satellite images written and the frame pairing."""

    centres: np.ndarray  # (K, 3) lat, lon, alt
    names: list[str]
    origins: list[list[int]]  # global pixel of each image's top-left pixel
    pair: np.ndarray  # (N,) the nearest image of each frame


def write_ford_fixture(
    out_root: str | Path,
    town: Town,
    drive: Any,
    frame: LocalFrame,
    sat: SatMosaic,
    *,
    n_frames: int | None = 4,
    options: FordFixtureOptions | None = None,
    T_cam2body: np.ndarray | None = None,
    caster: Any = None,
    overwrite: bool = False,
) -> FordFixture:
    """Write the first ``n_frames`` frames of ``drive`` (all if None) as a Ford log.

    ``drive`` has ``timestamps_s`` (N,), ``T_imu2enu`` (N, 4, 4: synthetic FLU IMU poses in
    ``frame``) and ``pose_at(t)``; ``sat`` is the town's satellite mosaic rendered in ``frame``
    at zoom 18, scale 2 (use :func:`ford_frame` for Ford-like coordinates). See the module
    docstring for the layout and its conventions. An existing ``<out_root>/<log>`` folder is
    an error (stale files would mix in) unless ``overwrite``, which deletes it first.
    """
    from sibcl_fg.synth.scene import SceneCaster

    opts = options or FordFixtureOptions()
    if (sat.zoom, sat.scale) != (SAT_ZOOM, SAT_SCALE):
        raise ValueError(
            f"the satellite mosaic must be zoom 18 scale 2, got {sat.zoom}, {sat.scale}"
        )
    out_root = Path(out_root)
    log_dir = out_root / opts.log_id
    if log_dir.exists():
        if not overwrite:
            raise FileExistsError(f"{log_dir}: exists; write the fixture into a fresh folder "
                                  "or pass overwrite=True")  # fmt: skip
        shutil.rmtree(log_dir)
    caster = caster if caster is not None else SceneCaster(town)
    n_all = len(drive.timestamps_s)
    n = n_all if n_frames is None else min(int(n_frames), n_all)
    if n < 1:
        raise ValueError("write_ford_fixture: no frames to write")
    times = np.asarray(drive.timestamps_s, np.float64)[:n]
    T_imu = np.asarray(drive.T_imu2enu, np.float64).reshape(-1, 4, 4)[:n]
    T_c2b = default_cam2body() if T_cam2body is None else np.asarray(T_cam2body, np.float64)
    K, size = _write_calibration(out_root / "V2", T_c2b, float(opts.image_scale))
    gps, rpy_ned, names = _ground_truth(T_imu, times, frame, opts.log_id)
    sats = _write_satellite_images(log_dir, T_imu, frame, sat, opts)
    _write_info_files(log_dir / "info_files", opts, names, gps, rpy_ned, sats)
    T_cam2imu = T_FRD2FLU @ T_c2b
    n_points = _write_frames(
        log_dir, town, drive, caster, opts, times, T_imu, T_cam2imu, K, size, names
    )
    fx = FordFixture(
        root=out_root,
        log_id=opts.log_id,
        names=names,
        T_imu2enu=T_imu,
        T_cam2body=T_c2b,
        K=K,
        image_size=size,
        gps=gps,
        rpy_ned_deg=rpy_ned,
        sat_centers=sats.centres,
        sat_names=sats.names,
        sat_origin_px=np.asarray(sats.origins, np.int64),
        pair=sats.pair,
        n_points=n_points,
        frame=frame,
    )
    _write_fixture_json(fx, opts)
    return fx


def _write_calibration(
    calib_dir: Path, T_c2b: np.ndarray, s: float
) -> tuple[np.ndarray, tuple[int, int]]:
    """The camera_info and camera -> body yaml files; returns K and (w, h) of the images (the
    real camera's size scaled by ``s``, K scaled alike in the pixel-centre convention)."""
    w, h = (round(FORD_IMAGE_SIZE[0] * s), round(FORD_IMAGE_SIZE[1] * s))
    K = FORD_K.copy()
    K[:2, :2] *= s
    K[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
    intr = {
        "header": {"frame_id": "camera_front_left"},
        "height": h,
        "width": w,
        "distortion_model": "plumb_bob",
        "D": [0.0] * 5,
        "K": [float(v) for v in K.ravel()],
        "R": [float(v) for v in np.eye(3).ravel()],
        "P": [float(v) for v in np.c_[K, np.zeros(3)].ravel()],
    }
    qw, qx, qy, qz = matrix_to_quaternion(T_c2b[:3, :3])
    extr = {
        "header": {"frame_id": "body"},
        "child_frame_id": "camera_front_left",
        "transform": {
            "translation": {k: float(v) for k, v in zip("xyz", T_c2b[:3, 3], strict=True)},
            "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
        },
    }
    atomic_write_text(calib_dir / "cameraFrontLeftIntrinsics.yaml", yaml.safe_dump(intr))
    atomic_write_text(calib_dir / "cameraFrontLeft_body.yaml", yaml.safe_dump(extr))
    return K, (w, h)


def _ground_truth(
    T_imu: np.ndarray, times: np.ndarray, frame: LocalFrame, log_id: str
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """In Ford's conventions: GPS (N, 3) lat, lon, alt; roll, pitch, heading (N, 3) deg NED;
    the frames' image names (microsecond timestamps)."""
    lat, lon, alt, roll, pitch, yaw = (np.asarray(v) for v in poses_to_oxts_latlon(T_imu, frame))
    heading = (90.0 - np.degrees(yaw) + 180.0) % 360.0 - 180.0
    rpy_ned = np.stack([np.degrees(roll), -np.degrees(pitch), heading], -1)
    gps = np.stack([lat, lon, alt], -1)
    t0 = log_date_posix(log_id)
    stamps = [int(round((t0 + float(t)) * 1e6)) for t in times]
    if len(set(stamps)) != len(times):
        raise ValueError("write_ford_fixture: two frames share one microsecond timestamp")
    return gps, rpy_ned, [f"{st}.png" for st in stamps]


def _write_satellite_images(
    log_dir: Path, T_imu: np.ndarray, frame: LocalFrame, sat: SatMosaic, opts: FordFixtureOptions
) -> _SatImages:
    """Satellite images centred near every ``sat_every``-th frame, snapped to pixel corners,
    and each frame paired with the nearest centre."""
    rng = np.random.default_rng([int(opts.seed), 301])
    picks = list(range(0, len(T_imu), max(int(opts.sat_every), 1)))
    centres, sat_names, origins = [], [], []
    for k, i in enumerate(picks):
        jitter = rng.uniform(-opts.sat_jitter_m, opts.sat_jitter_m, 2)
        px, py = frame.to_pixel(T_imu[i, :2, 3] + jitter, SAT_ZOOM, SAT_SCALE)
        cx, cy = int(round(float(px))), int(round(float(py)))
        clat, clon = (float(v) for v in pixel_to_latlon(float(cx), float(cy), SAT_ZOOM, SAT_SCALE))
        # the name's decimal text must give back the same corner (it does: repr round-trips)
        bx, by = latlon_to_pixel(clat, clon, SAT_ZOOM, SAT_SCALE)
        assert abs(float(bx) - cx) < 1e-6 and abs(float(by) - cy) < 1e-6
        gx0, gy0 = cx - SAT_SIZE_PX // 2, cy - SAT_SIZE_PX // 2
        img, _, _ = sat.crop(gx0, gy0, SAT_SIZE_PX, SAT_SIZE_PX)
        name = satellite_image_name(k, clat, clon)
        atomic_write_bytes(log_dir / "Satellite_Images_18" / name, png_bytes(img))
        centres.append([clat, clon, float(frame.alt0 + T_imu[i, 2, 3])])
        sat_names.append(name)
        origins.append([gx0, gy0])
    centres_a = np.asarray(centres, np.float64)
    c_local = np.asarray(frame.to_local(centres_a[:, 0], centres_a[:, 1]))[:, :2]
    dist = np.linalg.norm(T_imu[:, None, :2, 3] - c_local[None], axis=-1)
    pair = np.argmin(dist, axis=1).astype(np.int64)
    return _SatImages(centres_a, sat_names, origins, pair)


def _write_info_files(
    info: Path,
    opts: FordFixtureOptions,
    names: list[str],
    gps: np.ndarray,
    rpy_ned: np.ndarray,
    sats: _SatImages,
) -> None:
    """``info_files/``: the image name list and the ground-truth and pairing arrays."""
    atomic_write_text(
        info / f"{opts.log_id}-FL-names.txt", opts.names_header + "\n" + "\n".join(names) + "\n"
    )
    for fname, arr in (
        ("groundview_gps.npy", gps),
        ("groundview_rolls_pose_gt.npy", rpy_ned[:, 0]),
        ("groundview_pitchs_pose_gt.npy", rpy_ned[:, 1]),
        ("groundview_yaws_pose_gt.npy", rpy_ned[:, 2]),
        ("groundview_satellite_pair.npy", sats.pair),
        ("satellite_gps_center.npy", sats.centres),
    ):
        atomic_write_bytes(info / fname, npy_bytes(arr))


def _write_frames(
    log_dir: Path,
    town: Town,
    drive: Any,
    caster: Any,
    opts: FordFixtureOptions,
    times: np.ndarray,
    T_imu: np.ndarray,
    T_cam2imu: np.ndarray,
    K: np.ndarray,
    size: tuple[int, int],
    names: list[str],
) -> list[int]:
    """The prior map, then per frame the image and the map points the camera sees; returns
    the number of points written per frame."""
    from sibcl_fg.synth.camera_sim import render_camera

    map_xyz, map_cls = survey_map(
        caster,
        _survey_viewpoints(drive, opts, len(times)),
        opts,
        np.random.default_rng([opts.seed, 302]),
    )
    n_points = []
    for i, name in enumerate(names):
        T_cam2enu = T_imu[i] @ T_cam2imu
        dyn = moving_cars_at(town, drive, float(times[i]), opts.ego_clearance_m)
        image, _ = render_camera(
            caster,
            town,
            T_cam2enu,
            K,
            size,
            sun_dir_enu=np.asarray(opts.sun_dir_enu, np.float64),
            rng=np.random.default_rng([opts.seed, 303, i]),
            dynamic=dyn,
        )
        atomic_write_bytes(log_dir / f"{opts.log_id}-FL" / name, png_bytes(image))
        T_enu2cam = np.linalg.inv(T_cam2enu)
        p_cam = map_xyz @ T_enu2cam[:3, :3].T + T_enu2cam[:3, 3]
        keep = _visible(p_cam, map_xyz, K, size, caster, T_cam2enu[:3, 3], dyn, opts)
        atomic_write_bytes(
            log_dir / "pcd" / (name[: -len(".png")] + ".pcd"), pcd_bytes(p_cam[keep], map_cls[keep])
        )
        n_points.append(int(keep.sum()))
    return n_points


def _write_fixture_json(fx: FordFixture, opts: FordFixtureOptions) -> None:
    """``ford_fixture.json``: the fixture's own truth (not a Ford file)."""
    frame = fx.frame
    doc = {
        "generator": "sibcl_fg.synth.ford_layout",
        "log_id": opts.log_id,
        "local_frame": {"lat0_deg": frame.lat0, "lon0_deg": frame.lon0, "alt0_m": frame.alt0},
        "names": fx.names,
        "T_imu2enu": fx.T_imu2enu.tolist(),
        "T_cam2body": fx.T_cam2body.tolist(),
        "image_size": list(fx.image_size),
        "K": fx.K.tolist(),
        "satellite": {"names": fx.sat_names, "origin_px": fx.sat_origin_px.tolist()},
        "pair": fx.pair.tolist(),
        "n_points": fx.n_points,
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(opts).items()},
    }
    atomic_write_text(fx.root / "ford_fixture.json", json.dumps(doc, indent=1) + "\n")

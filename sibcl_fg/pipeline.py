"""The sequential localizer: KISS-ICP odometry + per-frame SIBCL satellite fixes, fused in GTSAM.

``smooth(cfg, out_dir)`` runs one drive of a KITTI raw layout (the synthetic world writes it)
in one of four modes:

* ``odometry``: KISS-ICP only, dead reckoning from frame 0's prior;
* ``single``: SIBCL on every frame from the paper's sampled prior (+-10 m, +-30 deg around the
  truth, seeded per frame), no fusion: the single-frame baseline on a sequence;
* ``online``: closed loop with iSAM2. Frame k's refinement starts from the fused estimate of
  frame k-1 composed with the odometry step k-1 -> k; the fix (pose and the solver's
  covariance, scaled and floored, ``sibcl_fg.fusion``) is gated and added as a robust
  ``PriorFactorPose2``; every estimate uses only the past;
* ``offline`` (default): the same closed-loop pass, then batch smoothing of the whole graph
  (odometry, bridges and the fixes the online pass used) with Levenberg-Marquardt.

Only frame 0 starts from a prior sampled like the paper's (``sample.init``, seed in config).

Satellite side: crops come from the XYZ tiles under ``ROOT/<sat_tiles>`` around the prior
(never the truth), with their origin on the coarsest feature stride; satellite GaFE features
are computed once per ``sat_window_px`` window on a ``sat_window_step_px`` grid and sliced for
every crop inside it (:class:`SatFeatureCache`), so consecutive frames share them. The LiDAR
points a frame uses are those inside the crop at the prior; the truth (OXTS) is used only to
score the result.

Outputs in ``out_dir`` (written atomically): ``trajectory.csv`` (the issue's columns; lat/lon/
yaw of the OXTS/IMU frame, heading convention of the packets), ``frames.csv`` (per frame: the
truth, prior, fix, decision and errors in the drive's local metric frame, for the plots),
``trajectory_kitti.txt`` and ``trajectory_tum.txt`` (camera image_02 poses in the local frame
whose origin is in ``summary.json``; height, roll and pitch are the IMU's, they are not
estimated) and the truth's in ``trajectory_gt_kitti.txt`` / ``trajectory_gt_tum.txt``,
``summary.json`` (counts, timing per stage, metrics) and ``config.yaml``.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sibcl_fg.config import (
    ConfigError,
    atomic_write_text,
    deep_merge,
    from_dict,
    save_config,
    to_dict,
)
from sibcl_fg.data.build import RawFrame, SampleConfig, build_sample
from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.sampling import InitPoseConfig, apply_offset, sample_init_offset
from sibcl_fg.data.satmap import SatCrop, SatelliteCoverageError, XyzTileMap, _make_crop
from sibcl_fg.eval.trajectory import distance_travelled, write_kitti, write_tum
from sibcl_fg.fusion.config import FusionConfig
from sibcl_fg.geometry.geodesy import LocalFrame, latlon_to_pixel, pixel_to_latlon
from sibcl_fg.geometry.map_pose import MapPose, pose_errors
from sibcl_fg.geometry.pose import Pose
from sibcl_fg.odometry.kiss import KissConfig

log = logging.getLogger(__name__)

MODES = ("odometry", "single", "online", "offline")

TRAJECTORY_COLUMNS = (
    "frame", "timestamp", "lat", "lon", "yaw_deg",
    "sigma_east_m", "sigma_north_m", "sigma_yaw_deg", "fix_used",
)  # fmt: skip
"""Columns of ``trajectory.csv`` (the issue's contract)."""

FRAMES_COLUMNS = (
    "frame", "index", "timestamp", "dist_m",
    "gt_east_m", "gt_north_m", "gt_yaw_deg",
    "prior_east_m", "prior_north_m", "prior_yaw_deg",
    "fix_east_m", "fix_north_m", "fix_yaw_deg", "fix_sigma_east_m", "fix_sigma_north_m",
    "fix_sigma_yaw_deg", "fix_status", "fix_mahalanobis2",
    "fix_cov_ee", "fix_cov_en", "fix_cov_ey", "fix_cov_nn", "fix_cov_ny", "fix_cov_yy",
    "est_east_m", "est_north_m", "est_yaw_deg",
    "cov_ee", "cov_en", "cov_nn", "cov_yy",
    "err_lateral_m", "err_longitudinal_m", "err_yaw_deg",
    "prior_err_lateral_m", "prior_err_longitudinal_m", "prior_err_yaw_deg",
    "fix_err_lateral_m", "fix_err_longitudinal_m", "fix_err_yaw_deg",
    "online_east_m", "online_north_m", "online_yaw_deg",
    "online_err_lateral_m", "online_err_longitudinal_m", "online_err_yaw_deg",
    "fix_outlier",
)  # fmt: skip
"""Columns of ``frames.csv`` (local metric frame of the drive; ``summary.json`` has its origin)."""


# --------------------------------------------------------------------------- config
def _default_sample() -> SampleConfig:
    return SampleConfig(image_size=(624, 192))


@dataclass
class SmoothConfig:
    """What ``sibcl-fg smooth`` runs; every field can be set as ``key=value``."""

    mode: str = "offline"  # odometry | single | online | offline
    root: Path = Path("data")  # the dataset root: raw_data/<date>/<drive>/ and the tiles
    drive: str = ""  # <date>_drive_<NNNN>_sync
    checkpoint: str = ""  # the SIBCL model ("" = the bundled default)
    model: dict[str, Any] = field(default_factory=dict)  # overrides of the checkpoint's model
    sample: SampleConfig = field(default_factory=_default_sample)  # image px, points, crop px
    kiss: KissConfig = field(default_factory=KissConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    sat_tiles: str = "tiles"  # XYZ tile folder (relative to root, or absolute)
    sat_zoom: int = 18  # slippy-map zoom of the tiles
    sat_scale: int = 2  # tile scale (512 px tiles)
    sat_window_px: int = 768  # px, side of a cached satellite feature window
    sat_window_step_px: int = 256  # px, grid of the cached windows
    sat_cache_windows: int = 4  # windows kept
    start: int = 0  # first frame index
    stop: int | None = None  # one past the last frame index (None: the whole drive)
    step: int = 1  # frame step
    # s after frame 0, [[t0, t1], ...]: windows without any fix (a simulated outage)
    outages_s: list[list[float]] = field(default_factory=list)
    # simulated gross outliers (robustness tests): this fraction of the fixes is moved by a
    # random 5-30 m (fix_outlier_range_m) in a random direction, seeded per frame
    fix_outlier_fraction: float = 0.0
    fix_outlier_range_m: list[float] = field(default_factory=lambda: [5.0, 30.0])
    # JSON with the fitted "cov_scale" of the fixes (sibcl-fg calibrate); "auto": the
    # checkpoint's <name>_calib.json when it exists; "": none. Multiplies fusion.fix.cov_scale.
    calibration: str = "auto"
    device: str = "auto"  # auto | cpu | cuda
    progress: bool = True  # tqdm bar

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_nested_range, check_range

        if self.mode not in MODES:
            raise ConfigError(f"mode: expected one of {', '.join(MODES)}, got {self.mode!r}")
        check_range("start", self.start, ge=0)
        check_range("stop", self.stop, ge=0, none_ok=True)
        if self.stop is not None and self.stop <= self.start:
            raise ConfigError(f"stop: must be > start ({self.start}), got {self.stop}")
        check_range("step", self.step, ge=1)
        check_range("fix_outlier_fraction", self.fix_outlier_fraction, ge=0, le=1)
        check_nested_range(self.model, "solver.iterations", "model", ge=1)
        if self.sat_window_px < self.sample.sat_size_px + self.sat_window_step_px - 1:
            raise ConfigError(
                f"sat_window_px={self.sat_window_px}: must be >= sample.sat_size_px + "
                f"sat_window_step_px - 1 = {self.sample.sat_size_px + self.sat_window_step_px - 1}"
                " so that every crop lies inside one window"
            )


def load_smooth_config(
    path: str | Path | None, overrides: list[str] | tuple[str, ...] = (), **fields: Any
) -> SmoothConfig:
    """Defaults <- YAML ``path`` <- ``fields`` (the command's options) <- ``key=value``."""
    from sibcl_fg.config import load_yaml, parse_overrides

    data: dict[str, Any] = load_yaml(path) if path is not None else {}
    data = deep_merge(data, {k: v for k, v in fields.items() if v is not None})
    data = deep_merge(data, parse_overrides(list(overrides)))
    try:
        return from_dict(SmoothConfig, data)
    except (ConfigError, TypeError) as err:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}smooth config: {err}") from err


# --------------------------------------------------------------------------- satellite cache
class SatFeatureCache:
    """Satellite GaFE features per ``window_px`` window of the tile map, sliced per crop.

    A crop of side ``S`` with its top-left global pixel ``(gx0, gy0)`` on the coarsest stride
    lies inside the window whose origin is ``(gx0, gy0)`` floored to ``step_px`` (the config
    checks ``window_px >= S + step_px - 1``). Windows that leave the tile coverage are filled
    black; a crop with no tile at all raises :class:`SatelliteCoverageError`.
    """

    def __init__(
        self,
        model: Any,
        tiles: XyzTileMap,
        window_px: int,
        step_px: int,
        device: torch.device,
        capacity: int = 4,
    ) -> None:
        self.model = model
        self.tiles = tiles
        self.window_px = int(window_px)
        self.step_px = int(step_px)
        self.device = device
        self.capacity = int(capacity)
        self.stride = max(model.cfg.strides) if model is not None else 16
        if self.window_px % self.stride or self.step_px % self.stride:
            raise ConfigError(
                f"sat_window_px={window_px} and sat_window_step_px={step_px} must be multiples "
                f"of the coarsest stride {self.stride}"
            )
        self._windows: OrderedDict[tuple[int, int], tuple[np.ndarray, Any]] = OrderedDict()
        self.computed = 0
        self.hits = 0
        self.gafe_ms = 0.0

    def crop_origin(self, lat: float, lon: float, size_px: int) -> tuple[int, int]:
        """Top-left global pixel of the ``size_px`` crop centred nearest to (lat, lon), on the
        coarsest stride."""
        px, py = latlon_to_pixel(float(lat), float(lon), self.tiles.zoom, self.tiles.scale)
        s = self.stride
        return (
            int(round((float(px) - size_px / 2.0) / s)) * s,
            int(round((float(py) - size_px / 2.0) / s)) * s,
        )

    def _window(self, wx: int, wy: int) -> tuple[np.ndarray, Any]:
        key = (wx, wy)
        if key in self._windows:
            self._windows.move_to_end(key)
            self.hits += 1
            return self._windows[key]
        img = self.tiles.read_window(wx, wy, self.window_px, self.window_px, fill_missing=True)
        levels = None
        if self.model is not None:
            t0 = time.perf_counter()
            x = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))).float() / 255.0
            with torch.no_grad():
                levels = self.model.satellite_features(x[None].to(self.device))
            self.gafe_ms += (time.perf_counter() - t0) * 1e3
        self.computed += 1
        self._windows[key] = (img, levels)
        while len(self._windows) > self.capacity:
            self._windows.popitem(last=False)
        return img, levels

    def crop(self, lat: float, lon: float, size_px: int) -> tuple[SatCrop, Any]:
        """The crop around (lat, lon) and its GaFE levels (None without a model)."""
        S = int(size_px)
        gx0, gy0 = self.crop_origin(lat, lon, S)
        wx = (gx0 // self.step_px) * self.step_px
        wy = (gy0 // self.step_px) * self.step_px
        img, levels = self._window(wx, wy)
        ox, oy = gx0 - wx, gy0 - wy
        crop_img = img[oy : oy + S, ox : ox + S]
        if not crop_img.any():
            raise SatelliteCoverageError(
                f"satellite crop at global pixel ({gx0}, {gy0}) {S} px: no tile on disk "
                f"({self.tiles.coverage()})"
            )
        z, sc = self.tiles.zoom, self.tiles.scale
        lat_c, lon_c = pixel_to_latlon(gx0 + S / 2.0, gy0 + S / 2.0, z, sc)
        crop = _make_crop(
            np.ascontiguousarray(crop_img), (float(lat_c), float(lon_c)), z, sc,
            f"{self.tiles.root} window ({gx0}, {gy0}) {S} px",
        )  # fmt: skip
        sliced = None
        if levels is not None:
            sliced = []
            for (f, a), s in zip(levels, self.model.cfg.strides, strict=True):
                ys, xs = slice(oy // s, (oy + S) // s), slice(ox // s, (ox + S) // s)
                sliced.append((f[..., ys, xs], a[..., ys, xs]))
        return crop, sliced


# --------------------------------------------------------------------------- helpers
def _planar_truth(T_imu2enu: np.ndarray) -> np.ndarray:
    """(east, north, yaw) of an IMU pose (4, 4) (yaw = heading of the x axis)."""
    return np.array(
        [T_imu2enu[0, 3], T_imu2enu[1, 3], math.atan2(T_imu2enu[1, 0], T_imu2enu[0, 0])]
    )


def _cov_world_from_box(init: InitPoseConfig) -> np.ndarray:
    """Covariance (m^2, rad^2) of a uniform prior box: sigma = half-width / sqrt(3)."""
    s_xy = max(init.lateral_m, init.longitudinal_m) / math.sqrt(3.0)
    s_yaw = math.radians(init.yaw_deg) / math.sqrt(3.0)
    return np.diag([s_xy**2, s_xy**2, s_yaw**2])


def _to_local(frame: LocalFrame, crop: SatCrop, pose_crop: np.ndarray) -> np.ndarray:
    """A pose (east, north, yaw) in the crop's local frame -> the drive's local frame."""
    lat, lon, _ = crop.local_frame().to_latlon(np.array([pose_crop[0], pose_crop[1]]))
    en = np.asarray(frame.to_local(float(lat), float(lon)), np.float64)
    return np.array([en[0], en[1], float(pose_crop[2])])


def _errors(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, 3) lateral m, longitudinal m, yaw deg of IMU poses (truth's axes)."""
    e = pose_errors(np.asarray(est, np.float64), np.asarray(gt, np.float64))
    return np.stack([e["lateral"], e["longitudinal"], e["yaw_deg"]], -1)


def _stats(a: np.ndarray) -> dict[str, float | None]:
    a = np.abs(np.asarray(a, np.float64))
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"median": None, "p95": None, "mean": None, "max": None}
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "mean": float(a.mean()),
        "max": float(a.max()),
    }


def trajectory_metrics(est: np.ndarray, gt: np.ndarray) -> dict[str, Any]:
    """Per-axis error stats, ATE (position RMSE) and drift (slope of the position error
    against the distance travelled, m per 100 m) of IMU poses (N, 3) against the truth."""
    err = _errors(est, gt)
    pos = np.linalg.norm(np.asarray(est)[:, :2] - np.asarray(gt)[:, :2], axis=1)
    dist = distance_travelled(np.asarray(gt)[:, :2])
    ok = np.isfinite(pos)
    slope = None
    if ok.sum() >= 2 and np.ptp(dist[ok]) > 0:
        slope = float(np.polyfit(dist[ok], pos[ok], 1)[0] * 100.0)
    return {
        "n_frames": len(gt),
        "length_m": float(dist[-1]) if len(dist) else 0.0,
        "lateral_m": _stats(err[:, 0]),
        "longitudinal_m": _stats(err[:, 1]),
        "yaw_deg": _stats(err[:, 2]),
        "position_m": _stats(pos),
        "ate_rmse_m": float(np.sqrt(np.mean(pos[ok] ** 2))) if ok.any() else None,
        "drift_m_per_100m": slope,
    }


def _csv_text(columns: tuple[str, ...], rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in columns])
    return buf.getvalue()


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "1" if v else "0"
    if isinstance(v, (float, np.floating)):
        return "nan" if not math.isfinite(float(v)) else f"{float(v):.12g}"  # lat: 1e-5 m
    return str(v)


# --------------------------------------------------------------------------- the run
@dataclass
class _FrameState:
    """Everything kept about one processed frame."""

    index: int
    name: str
    timestamp: float
    gt: np.ndarray  # (3,) IMU pose, local frame
    roll_pitch: np.ndarray  # (2,) rad
    height_m: float  # IMU height in the local frame
    prior: np.ndarray  # (3,) the refinement's start
    prior_cov: np.ndarray | None = None  # (3, 3) its world covariance (m^2, m rad, rad^2)
    fix: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    fix_cov: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    fix_failed: bool = True
    fix_quality: float = float("nan")  # the model's quality score of the fix, [0, 1]
    status: str = "no_fix"
    mahalanobis2: float = float("nan")
    est: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    est_cov: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    outlier: bool = False  # the fix was replaced by a simulated outlier


def _inject_outlier(cfg: SmoothConfig, st: _FrameState, key: str) -> None:
    """Replace the fix by a gross outlier with probability ``fix_outlier_fraction`` (the
    covariance is kept: the fusion must notice by itself)."""
    from sibcl_fg.data.sampling import frame_rng

    rng = frame_rng(key, cfg.sample.init.seed, stream=7)
    if rng.uniform() >= cfg.fix_outlier_fraction:
        return
    lo, hi = (float(v) for v in cfg.fix_outlier_range_m)
    r, phi = rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * math.pi)
    st.fix = st.fix + np.array([r * math.cos(phi), r * math.sin(phi), 0.0])
    st.outlier = True


def _in_outage(t_rel_s: float, outages: list[list[float]]) -> bool:
    return any(len(w) == 2 and w[0] <= t_rel_s < w[1] for w in outages)


def smooth(
    cfg: SmoothConfig,
    out_dir: str | Path,
    model: Any = None,
    checkpoint_path: str | Path | None = None,
) -> dict[str, Any]:
    """Run the sequential localizer on ``cfg.drive`` (see the module docstring); returns the
    summary dict (also in ``out_dir/summary.json``). ``model``: an already built SIBCL model
    (default: load ``cfg.checkpoint`` or the bundled one; not needed in ``odometry`` mode);
    ``checkpoint_path``: the file it came from (recorded, and where ``calibration: auto``
    looks for ``<name>_calib.json``)."""
    from tqdm import tqdm

    from sibcl_fg.data.kitti import KittiSequence
    from sibcl_fg.fusion import OnlineSmoother, fix_covariance, smooth_batch
    from sibcl_fg.odometry.kiss import KissOdometry, planar_deltas

    t_all = time.perf_counter()
    out = Path(out_dir)
    root = Path(cfg.root)
    if "_drive_" not in cfg.drive:
        raise ConfigError(f"drive: expected <date>_drive_<NNNN>_sync, got {cfg.drive!r}")
    date = cfg.drive.split("_drive_")[0]
    drive_no = cfg.drive.split("_drive_")[1][:4]
    raw = root / "raw_data" if (root / "raw_data").is_dir() else root
    # the model's modes decode each image on loading: a corrupt one skips its frame (bridged
    # like a corrupt scan) instead of failing the drive when the fix needs it
    verify = "header" if cfg.mode == "odometry" else "decode"
    seq = KittiSequence(raw, date, drive_no, start=cfg.start, stop=cfg.stop, step=cfg.step,
                        verify_images=verify)  # fmt: skip
    if len(seq) < 2:
        raise DataError(
            f"{seq.drive.path}: {len(seq)} frame(s) selected; the sequential localizer needs >= 2"
        )
    calib = seq.drive.calib
    frame = seq.frame
    if frame is None:
        raise DataError(f"{seq.drive.path}: no readable OXTS packet (the local frame needs one)")

    uses_model = cfg.mode != "odometry"
    device = torch.device("cpu")
    ckpt_path = Path(checkpoint_path) if checkpoint_path is not None else None
    if uses_model and model is None:
        model, ckpt_path, device = load_model(cfg)
    elif uses_model:
        device = next(model.parameters()).device
    calib_info = None
    if uses_model:
        calib_info = _apply_calibration(cfg, ckpt_path)
    cache = None
    if uses_model:
        tiles_root = root / cfg.sat_tiles  # an absolute sat_tiles replaces root
        tiles = XyzTileMap(tiles_root, cfg.sat_zoom, cfg.sat_scale)
        cache = SatFeatureCache(model, tiles, cfg.sat_window_px, cfg.sat_window_step_px, device,
                                cfg.sat_cache_windows)  # fmt: skip

    kiss = KissOdometry(cfg.kiss) if cfg.mode != "single" else None
    T_velo2imu = calib.T_velo2imu
    prior_cov0 = _cov_world_from_box(cfg.sample.init)
    stages = ("load_s", "odometry_s", "sample_s", "gafe_s", "lm_s", "fusion_s", "batch_s")
    timing = {k: 0.0 for k in stages}
    states: list[_FrameState] = []
    deltas: list[np.ndarray | None] = []
    dts: list[float] = []
    smoother = None
    prev_T: np.ndarray | None = None
    prev_rp: np.ndarray | None = None
    prev_ok = True  # False after a skipped frame: the next step is bridged
    t_first: float | None = None
    n_bridged = 0
    bar = tqdm(seq.indices, desc=f"smooth {cfg.mode}", disable=not cfg.progress, unit="frame")
    for index in bar:
        t0 = time.perf_counter()
        try:
            fr = seq.load(index)
        except DataError as err:
            seq._skip(index, str(err))
            prev_ok = False
            timing["load_s"] += time.perf_counter() - t0
            continue
        timing["load_s"] += time.perf_counter() - t0
        assert fr.oxts is not None and fr.T_imu2enu is not None
        gt = _planar_truth(fr.T_imu2enu)
        rp = np.asarray(fr.oxts[3:5], np.float64)
        if t_first is None:
            t_first = fr.timestamp
        key = f"{date}/{cfg.drive}/{fr.name}.png"

        # odometry
        delta = None
        if kiss is not None:
            t0 = time.perf_counter()
            T = kiss.register(fr.points[:, :3], fr.time_frac)
            if prev_T is not None and prev_ok:
                delta = planar_deltas(np.stack([prev_T, T]), T_velo2imu, np.stack([prev_rp, rp]))[0]
            prev_T, prev_rp, prev_ok = T, rp, True
            timing["odometry_s"] += time.perf_counter() - t0

        # prior of the refinement
        from_box = not states or cfg.mode == "single"  # the paper's prior box: its window
        if from_box:
            off = sample_init_offset(key, cfg.sample.init)
            prior = apply_offset(MapPose(torch.tensor(gt)), *off).numpy().astype(np.float64)
            pred_cov = prior_cov0
        if states:
            dt = fr.timestamp - states[-1].timestamp
            deltas.append(delta)
            dts.append(dt)
            if delta is None:
                n_bridged += 1
        if smoother is not None:
            t0 = time.perf_counter()
            prior, pred_cov = smoother.predict(delta, dts[-1])
            timing["fusion_s"] += time.perf_counter() - t0
        st = _FrameState(index, fr.name, fr.timestamp, gt, rp, float(fr.T_imu2enu[2, 3]),
                         np.asarray(prior, np.float64),
                         None if from_box else np.asarray(pred_cov, np.float64))  # fmt: skip

        # satellite fix
        fix_allowed = uses_model and not _in_outage(fr.timestamp - t_first, cfg.outages_s)
        if fix_allowed:
            _refine(cfg, model, cache, calib, fr, frame, st, key, timing, device)
            if cfg.fix_outlier_fraction > 0 and st.status == "fix":
                _inject_outlier(cfg, st, key)
        elif uses_model:
            st.status = "outage"

        # fusion
        if cfg.mode in ("odometry", "online", "offline"):
            t0 = time.perf_counter()
            if smoother is None:
                smoother = OnlineSmoother(cfg.fusion, st.prior, prior_cov0)
            fix = st.fix if np.all(np.isfinite(st.fix)) else None
            cov = st.fix_cov if fix is not None else None
            dec = smoother.correct(fix, cov, failed=st.fix_failed, quality=st.fix_quality)
            if st.status not in ("outage", "no_coverage", "failed") or dec.used:
                st.status = dec.reason
            st.mahalanobis2 = dec.mahalanobis2
            st.est, st.est_cov = smoother.estimate()
            timing["fusion_s"] += time.perf_counter() - t0
        else:  # single: the fix itself, or the prior where it failed
            ok = not st.fix_failed and np.all(np.isfinite(st.fix))
            st.est = st.fix.copy() if ok else st.prior.copy()
            st.est_cov = fix_covariance(st.fix_cov, cfg.fusion.fix) if ok else pred_cov
            st.status = "used" if ok else st.status
        states.append(st)
    bar.close()
    if len(states) < 2:
        raise DataError(
            f"{seq.drive.path}: only {len(states)} readable frame(s) (skipped: {seq.skipped}); "
            "the sequential localizer needs >= 2"
        )

    # offline: batch smoothing over the same factors
    online_est = np.stack([s.est for s in states])
    if cfg.mode == "offline":
        t0 = time.perf_counter()
        d = np.stack([np.full(3, np.nan) if x is None else x for x in deltas])
        fix_pose = np.stack([s.fix for s in states])
        fix_cov = np.stack([s.fix_cov for s in states])
        use = np.array([s.status == "used" for s in states])
        est, est_cov = smooth_batch(cfg.fusion, states[0].prior, prior_cov0, d, np.asarray(dts),
                                    fix_pose, fix_cov, use, initial=online_est)  # fmt: skip
        for s, e, c in zip(states, est, est_cov, strict=True):
            s.est, s.est_cov = e, c
        timing["batch_s"] += time.perf_counter() - t0

    summary = _write_outputs(cfg, out, states, frame, calib, seq, timing, n_bridged, cache,
                             ckpt_path, online_est, t_all)  # fmt: skip
    if calib_info is not None:
        summary["calibration"] = calib_info
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def calibration_path(checkpoint: str | Path) -> Path:
    """``<checkpoint without suffix>_calib.json``: where a model's fix calibration lives."""
    p = Path(checkpoint)
    return p.with_name(p.stem + "_calib.json")


def _apply_calibration(cfg: SmoothConfig, ckpt_path: Path | None) -> dict[str, Any] | None:
    """Multiply ``cfg.fusion.fix.cov_scale`` by the calibration file's ``cov_scale``."""
    if cfg.calibration == "":
        return None
    if cfg.calibration == "auto":
        if ckpt_path is None:
            return None
        path = calibration_path(ckpt_path)
        if not path.is_file():
            log.warning("no fix calibration %s: fixes keep the solver covariance x %g",
                        path, cfg.fusion.fix.cov_scale)  # fmt: skip
            return None
    else:
        path = Path(cfg.calibration)
    try:
        data = json.loads(path.read_text())
        scale = float(data["cov_scale"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(
            f"calibration {path}: expected JSON with a number 'cov_scale' ({err})"
        ) from err
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"calibration {path}: cov_scale must be > 0, got {scale}")
    cfg.fusion.fix.cov_scale *= scale
    return {"file": str(path), "cov_scale": scale, "effective_cov_scale": cfg.fusion.fix.cov_scale}


def read_frames_csv(path: str | Path) -> dict[str, np.ndarray]:
    """``frames.csv`` of a run as columns (floats; ``frame`` and ``fix_status`` as strings)."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err})") from err
    if not rows:
        raise DataError(f"{path}: no frames")
    missing = [c for c in FRAMES_COLUMNS if c not in rows[0]]
    if missing:
        raise DataError(f"{path}: not a frames.csv of sibcl-fg smooth (missing {missing[:4]})")
    out: dict[str, np.ndarray] = {}
    for c in FRAMES_COLUMNS:
        vals = [r[c] for r in rows]
        if c in ("frame", "fix_status"):
            out[c] = np.asarray(vals)
        else:
            out[c] = np.asarray([float(v) if v != "" else np.nan for v in vals], np.float64)
    return out


def fix_errors_and_covariances(cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """World errors (N, 3) (east_m, north_m, yaw_rad) and solver covariances (N, 3, 3) of the
    fixes of a frames.csv (rows without a fix are NaN)."""
    err = np.stack([
        cols["fix_east_m"] - cols["gt_east_m"],
        cols["fix_north_m"] - cols["gt_north_m"],
        np.radians(cols["fix_yaw_deg"] - cols["gt_yaw_deg"]),
    ], -1)  # fmt: skip
    err[:, 2] = np.remainder(err[:, 2] + np.pi, 2 * np.pi) - np.pi
    c = cols
    cov = np.stack([
        np.stack([c["fix_cov_ee"], c["fix_cov_en"], c["fix_cov_ey"]], -1),
        np.stack([c["fix_cov_en"], c["fix_cov_nn"], c["fix_cov_ny"]], -1),
        np.stack([c["fix_cov_ey"], c["fix_cov_ny"], c["fix_cov_yy"]], -1),
    ], -2)  # fmt: skip
    return err, cov


def calibrate_fixes(run_dirs: list[str | Path]) -> dict[str, Any]:
    """Fit the covariance scale of the SIBCL fixes on runs (``frames.csv``, best of mode
    ``single`` on validation drives) so that the fixes are statistically consistent: returns
    ``{"cov_scale", "n_fixes", "nees_median_raw", "nees_median_scaled", "nees_mean_inliers",
    "inlier_fraction", "runs"}`` (NEES of 3-DoF: median 2.37, mean 3 when consistent)."""
    from sibcl_fg.fusion import fit_cov_scale, nees
    from sibcl_fg.fusion.noise import chi2_3_ppf

    errs, covs = [], []
    for d in run_dirs:
        cols = read_frames_csv(Path(d) / "frames.csv")
        e, c = fix_errors_and_covariances(cols)
        ok = np.isfinite(e).all(1) & np.isfinite(c).all((1, 2))
        errs.append(e[ok])
        covs.append(c[ok])
    err, cov = np.concatenate(errs), np.concatenate(covs)
    if len(err) < 10:
        raise DataError(f"calibrate: {len(err)} fixes in {run_dirs}; need >= 10")
    scale = float(fit_cov_scale(err, cov))
    d2 = nees(err, cov)
    d2s = d2 / scale
    gate = chi2_3_ppf(0.999)
    inl = d2s <= gate
    return {
        "cov_scale": scale,
        "n_fixes": int(len(err)),
        "nees_median_raw": float(np.nanmedian(d2)),
        "nees_median_scaled": float(np.nanmedian(d2s)),
        "nees_mean_inliers": float(np.mean(d2s[inl])) if inl.any() else None,
        "inlier_fraction": float(np.mean(inl)),
        "runs": [str(d) for d in run_dirs],
    }


def load_model(cfg: SmoothConfig) -> tuple[Any, Path, torch.device]:
    """The SIBCL model of ``cfg.checkpoint`` (or the bundled one) with ``cfg.model`` overrides,
    in eval mode on ``cfg.device``: ``(model, checkpoint path, device)``."""
    from sibcl_fg.checkpoint import load_checkpoint, load_state_checked
    from sibcl_fg.evaluate import _model_config, resolve_checkpoint, resolve_device
    from sibcl_fg.models import SIBCLModel

    path = resolve_checkpoint(cfg.checkpoint or None)
    ckpt = load_checkpoint(path, map_location="cpu")
    model_cfg = _model_config(ckpt, cfg.model)
    model = SIBCLModel(model_cfg)
    diffs = load_state_checked(model, ckpt, model_cfg, source=path)
    if diffs:
        log.info("model config differs from the checkpoint's: %s", "; ".join(diffs))
    device = resolve_device(cfg.device)
    model.to(device).eval()
    return model, path, device


SEARCH_MIN_WINDOW_M = 3.0
"""m: the smallest half window of the search around a fused prior."""


def _search_window(model: Any, st: _FrameState, crop: Any) -> torch.Tensor | None:
    """(1,) half window of the search: 3 sigma of the prior's position covariance, at least
    :data:`SEARCH_MIN_WINDOW_M`, at most the crop's half side less 5 m (None: the model's
    configured window, e.g. the paper's prior box of frame 0 or mode single)."""
    if getattr(model.cfg, "mode", "lm") != "search" or st.prior_cov is None:
        return None
    C = np.asarray(st.prior_cov, np.float64)[:2, :2]
    if not np.all(np.isfinite(C)):
        return None
    sigma = math.sqrt(max(float(np.linalg.eigvalsh(0.5 * (C + C.T)).max()), 0.0))
    half = crop.gamma * crop.size / 2.0 - 5.0
    w = min(max(3.0 * sigma, SEARCH_MIN_WINDOW_M), half)
    return torch.tensor([w], dtype=torch.float64)


def _refine(
    cfg: SmoothConfig,
    model: Any,
    cache: SatFeatureCache,
    calib: Any,
    fr: Any,
    frame: LocalFrame,
    st: _FrameState,
    key: str,
    timing: dict[str, float],
    device: torch.device,
) -> None:
    """One SIBCL refinement from ``st.prior``; fills ``st.fix``, ``fix_cov``, ``fix_failed``."""
    from sibcl_fg.data.sample import collate_samples

    t0 = time.perf_counter()
    lat_p, lon_p, _ = frame.to_latlon(np.array([st.prior[0], st.prior[1]]))
    g0 = cache.gafe_ms
    try:
        crop, levels = cache.crop(float(lat_p), float(lon_p), cfg.sample.sat_size_px)
    except SatelliteCoverageError as err:
        log.warning("frame %s: %s", fr.name, err)
        st.status = "no_coverage"
        timing["sample_s"] += time.perf_counter() - t0
        return
    gafe_window_s = (cache.gafe_ms - g0) / 1e3
    timing["gafe_s"] += gafe_window_s
    oxts = fr.oxts
    lat, lon, _, roll, pitch, yaw = (float(v) for v in oxts[:6])
    raw = RawFrame(
        image_rgb=fr.image, K=calib.K, points_velo=fr.points, T_velo2cam=calib.T_velo2cam2,
        T_cam2imu=calib.T_cam2imu, lat=lat, lon=lon, roll=roll, pitch=pitch, yaw=yaw, sat=crop,
        timestamp=fr.timestamp, ids={"key": key, "frame": fr.name},
    )  # fmt: skip
    sample = build_sample(
        raw, cfg.sample, init_latlon_yaw=(float(lat_p), float(lon_p), float(st.prior[2]))
    )
    batch = collate_samples([sample]).to(device)
    timing["sample_s"] += time.perf_counter() - t0 - gafe_window_s
    pred = model.predict(batch, levels, _search_window(model, st, crop))
    timing["gafe_s"] += pred["timing"]["gafe_ms"] / 1e3
    timing["lm_s"] += pred["timing"]["lm_ms"] / 1e3
    pose_crop = pred["pose"][0].detach().cpu().double().numpy()
    failed = bool(pred["failed"][0])
    cov = pred["covariance"][0].detach().cpu().double().numpy()
    st.fix_failed = failed
    st.fix_quality = float(pred["quality"][0]) if pred.get("quality") is not None else 1.0
    if failed or not np.all(np.isfinite(pose_crop)):
        st.status = "failed"
        return
    fix = _to_local(frame, crop, pose_crop)
    fix[2] = math.remainder(fix[2], 2 * math.pi)
    st.fix, st.fix_cov = fix, cov
    st.status = "fix"


def _outage_report(
    states: list[_FrameState], est: np.ndarray, gt: np.ndarray, outages: list[list[float]]
) -> list[dict[str, Any]]:
    """Per simulated outage: the largest position error inside it, the error when fixes
    return, and the recovery time: seconds after the outage until the error is back within
    max(1.5 x the median error before the outage, 0.5 m) (None if it never is)."""
    t = np.array([s.timestamp for s in states]) - states[0].timestamp
    pos = np.linalg.norm(est[:, :2] - gt[:, :2], axis=1)
    out = []
    for t0, t1 in outages:
        inside = (t >= t0) & (t < t1)
        before, after = t < t0, t >= t1
        ref = max(1.5 * float(np.median(pos[before])) if before.any() else 0.0, 0.5)
        rec = None
        if after.any():
            ok = np.flatnonzero(after & (pos <= ref))
            rec = float(t[ok[0]] - t1) if ok.size else None
        out.append({
            "from_s": t0, "to_s": t1, "frames": int(inside.sum()),
            "max_error_m": float(pos[inside].max()) if inside.any() else None,
            "error_at_return_m": float(pos[after][0]) if after.any() else None,
            "recovered_within_m": ref, "recovery_s": rec,
        })  # fmt: skip
    return out


def _write_outputs(
    cfg: SmoothConfig,
    out: Path,
    states: list[_FrameState],
    frame: LocalFrame,
    calib: Any,
    seq: Any,
    timing: dict[str, float],
    n_bridged: int,
    cache: SatFeatureCache | None,
    ckpt_path: Path | None,
    online_est: np.ndarray,
    t_all: float,
) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    gt = np.stack([s.gt for s in states])
    est = np.stack([s.est for s in states])
    prior = np.stack([s.prior for s in states])
    fix = np.stack([s.fix for s in states])
    cov = np.stack([s.est_cov for s in states])
    err = _errors(est, gt)
    err_prior = _errors(prior, gt)
    err_fix = _errors(fix, gt)
    online = online_est if cfg.mode == "offline" else np.full_like(est, np.nan)
    err_online = _errors(online, gt)
    dist = distance_travelled(gt[:, :2])
    lat, lon, _ = frame.to_latlon(np.concatenate([est[:, :2], np.zeros((len(est), 1))], 1))
    sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))

    traj_rows, frame_rows = [], []
    for k, s in enumerate(states):
        traj_rows.append({
            "frame": s.name, "timestamp": s.timestamp, "lat": float(lat[k]),
            "lon": float(lon[k]), "yaw_deg": math.degrees(math.remainder(s.est[2], 2 * math.pi)),
            "sigma_east_m": sig[k, 0], "sigma_north_m": sig[k, 1],
            "sigma_yaw_deg": math.degrees(sig[k, 2]), "fix_used": s.status == "used",
        })  # fmt: skip
        fs = np.sqrt(np.abs(np.diag(s.fix_cov)))  # NaN where there is no fix
        frame_rows.append({
            "frame": s.name, "index": s.index, "timestamp": s.timestamp, "dist_m": dist[k],
            "gt_east_m": s.gt[0], "gt_north_m": s.gt[1], "gt_yaw_deg": math.degrees(s.gt[2]),
            "prior_east_m": s.prior[0], "prior_north_m": s.prior[1],
            "prior_yaw_deg": math.degrees(s.prior[2]),
            "fix_east_m": s.fix[0], "fix_north_m": s.fix[1], "fix_yaw_deg": math.degrees(s.fix[2]),
            "fix_sigma_east_m": fs[0], "fix_sigma_north_m": fs[1],
            "fix_sigma_yaw_deg": math.degrees(fs[2]), "fix_status": s.status,
            "fix_mahalanobis2": s.mahalanobis2,
            "fix_cov_ee": s.fix_cov[0, 0], "fix_cov_en": s.fix_cov[0, 1],
            "fix_cov_ey": s.fix_cov[0, 2], "fix_cov_nn": s.fix_cov[1, 1],
            "fix_cov_ny": s.fix_cov[1, 2], "fix_cov_yy": s.fix_cov[2, 2],
            "est_east_m": s.est[0], "est_north_m": s.est[1], "est_yaw_deg": math.degrees(s.est[2]),
            "cov_ee": cov[k, 0, 0], "cov_en": cov[k, 0, 1], "cov_nn": cov[k, 1, 1],
            "cov_yy": cov[k, 2, 2],
            "err_lateral_m": err[k, 0], "err_longitudinal_m": err[k, 1], "err_yaw_deg": err[k, 2],
            "prior_err_lateral_m": err_prior[k, 0], "prior_err_longitudinal_m": err_prior[k, 1],
            "prior_err_yaw_deg": err_prior[k, 2],
            "fix_err_lateral_m": err_fix[k, 0], "fix_err_longitudinal_m": err_fix[k, 1],
            "fix_err_yaw_deg": err_fix[k, 2],
            "online_east_m": online[k, 0], "online_north_m": online[k, 1],
            "online_yaw_deg": math.degrees(online[k, 2]),
            "online_err_lateral_m": err_online[k, 0],
            "online_err_longitudinal_m": err_online[k, 1],
            "online_err_yaw_deg": err_online[k, 2],
            "fix_outlier": s.outlier,
        })  # fmt: skip
    atomic_write_text(out / "trajectory.csv", _csv_text(TRAJECTORY_COLUMNS, traj_rows))
    atomic_write_text(out / "frames.csv", _csv_text(FRAMES_COLUMNS, frame_rows))

    # camera poses in the local frame (evo's KITTI and TUM formats)
    # image_02 camera poses in the local frame (evo's KITTI and TUM formats), the estimate
    # and the truth (OXTS) side by side: evo_ape kitti trajectory_gt_kitti.txt trajectory_kitti.txt
    T_cam2imu = Pose.from_4x4(torch.from_numpy(calib.T_cam2imu).double())
    rp = torch.tensor(np.stack([s.roll_pitch for s in states]), dtype=torch.float64)
    height = torch.tensor([s.height_m for s in states], dtype=torch.float64)
    stamps = np.array([s.timestamp for s in states])
    for name, poses in (("trajectory", est), ("trajectory_gt", gt)):
        T_imu = MapPose(torch.from_numpy(poses)).to_se3(rp[:, 0], rp[:, 1], height)
        T = (T_imu @ T_cam2imu).to_4x4().numpy()
        write_kitti(out / f"{name}_kitti.txt", T)
        write_tum(out / f"{name}_tum.txt", stamps, T)

    statuses: dict[str, int] = {}
    for s in states:
        statuses[s.status] = statuses.get(s.status, 0) + 1
    n = len(states)
    total_s = time.perf_counter() - t_all
    metrics = trajectory_metrics(est, gt)
    summary: dict[str, Any] = {
        "mode": cfg.mode,
        "drive": cfg.drive,
        "root": str(cfg.root),
        "checkpoint": str(ckpt_path) if ckpt_path else None,
        "n_frames": n,
        "frames_skipped": [{"index": i, "reason": r} for i, r in seq.skipped],
        "n_bridged": n_bridged,
        "fixes": {
            "used": statuses.get("used", 0),
            "rejected": sum(v for k, v in statuses.items() if k not in ("used",)),
            "by_status": statuses,
        },
        "local_frame": {
            "lat0": frame.lat0,
            "lon0": frame.lon0,
            "alt0": frame.alt0,
            "scale": frame.scale,
            "kind": "KITTI devkit scaled Mercator (ENU)",
        },
        "metrics": metrics,
        "metrics_prior": trajectory_metrics(prior, gt),
        "metrics_fixes": trajectory_metrics(fix, gt),
        "timing_s": {**timing, "total_s": total_s},
        "timing_ms_per_frame": {k.replace("_s", "_ms"): 1e3 * v / n for k, v in timing.items()}
        | {"total_ms": 1e3 * total_s / n},
        "frames_per_s": n / total_s if total_s > 0 else None,
    }
    if cfg.mode == "offline":
        summary["metrics_online"] = trajectory_metrics(online_est, gt)
    if cfg.outages_s:
        summary["outages"] = _outage_report(states, est, gt, cfg.outages_s)
    if cfg.fix_outlier_fraction > 0:
        summary["simulated_outliers"] = {
            "fraction": cfg.fix_outlier_fraction,
            "n": sum(s.outlier for s in states),
            "used": sum(s.outlier and s.status == "used" for s in states),
        }
    if cache is not None:
        summary["sat_cache"] = {"windows_computed": cache.computed, "hits": cache.hits}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
    save_config(to_dict(cfg), out)
    return summary


__all__ = [
    "FRAMES_COLUMNS",
    "MODES",
    "TRAJECTORY_COLUMNS",
    "SatFeatureCache",
    "SmoothConfig",
    "calibrate_fixes",
    "calibration_path",
    "fix_errors_and_covariances",
    "load_model",
    "load_smooth_config",
    "read_frames_csv",
    "smooth",
    "trajectory_metrics",
]

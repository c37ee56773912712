"""The one place where raw pieces (image, calibration, scan, OXTS, satellite crop) become a
:class:`~sibcl_fg.data.sample.Sample`, shared by the KITTI and Ford loaders.

Chain (frames as in ``docs/CONVENTIONS.md`` and ``data/sample.py``):

1. The image is resized to ``cfg.image_size`` if set (``cv2.resize``; ``Camera.scale`` keeps
   the pixel-centre convention, which is cv2's).
2. ``p_cam = T_velo2cam p_velo``; valid points have ``min_depth_m <= z <= max_depth_m``,
   project inside the (resized) image and, at the TRUE pose, inside the satellite crop with
   their bilinear neighbours (``SatelliteProjection.valid``: ``uv`` in ``[0, S - 1]``).
3. ``pose_gt``: the GPS ``(lat, lon)`` in the sample's local frame (scaled Mercator at
   ``sat.center_latlon``, scale ``cos(lat_ref)``, origin at the crop's reference pixel) and
   the OXTS yaw; roll and pitch go to ``roll_pitch``. A point then maps to the crop as
   ``uv = body_to_sat_uv(Ry(pitch) Rx(roll) T_cam2imu p_cam, pose_gt, sat_proj)``.
4. ``n_points`` of the valid points are drawn without replacement (per-frame seeded); with
   fewer, all are kept and the rest is padding (repeated valid points, or ``(0, 0, 10)`` m
   when there are none) with ``points_mask`` False.
5. ``pose_init = apply_offset(pose_gt, *offset)``, the offset given or drawn by
   :func:`~sibcl_fg.data.sampling.sample_init_offset` from the frame key.

Tensors are float32, except ``sat_center_latlon`` and ``timestamp``, which are float64
(float32 would round a KITTI latitude to ~0.4 m and a POSIX time to ~2 minutes).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch

from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.sample import Sample
from sibcl_fg.data.sampling import InitPoseConfig, apply_offset, frame_rng, sample_init_offset
from sibcl_fg.data.satmap import SatCrop
from sibcl_fg.geometry.camera import Camera
from sibcl_fg.geometry.map_pose import MapPose, pose_errors
from sibcl_fg.geometry.pose import Pose, euler_zyx_to_R
from sibcl_fg.geometry.satellite import SatelliteProjection, body_to_sat_uv

PAD_POINT_CAM = (0.0, 0.0, 10.0)
"""Padding point (camera frame, m) when a frame has no valid point at all."""

MAX_IMAGE_SIDE_PX = 8192
MAX_POINTS = 1_000_000
MAX_SAT_SIZE_PX = 8192
"""Upper bounds of ``SampleConfig`` sizes: beyond them one sample alone fills the memory."""


@dataclass
class SampleConfig:
    """How a sample is assembled."""

    image_size: tuple[int, int] | None = None  # (w, h) px; None keeps the native size
    n_points: int = 5000  # LiDAR points per sample (paper: 5000)
    sat_size_px: int = 512  # px, side of the satellite crop (the paper uses 1280)
    min_depth_m: float = 0.5  # m, camera z of the nearest kept point
    max_depth_m: float = 120.0  # m, camera z of the farthest kept point
    # m: the satellite crop is centred on a point drawn uniformly in +-crop_jitter_m (east and
    # north) around the GPS position, independently of the prior, so that the crop centre
    # tells nothing (training: 10; the paper's evaluation protocol: 0, the GPS point)
    crop_jitter_m: float = 0.0
    init: InitPoseConfig = field(default_factory=InitPoseConfig)

    def __post_init__(self) -> None:
        from sibcl_fg.config import ConfigError, check_range

        # "sample.<key>: ..." -> from_dict names the dotted key (``data.sample.n_points``)
        if self.image_size is not None:
            size = tuple(self.image_size)
            if len(size) != 2:
                raise ConfigError(f"sample.image_size: expected [w, h] px, got {list(size)}")
            for side, v in zip(("w", "h"), size, strict=True):
                check_range(f"sample.image_size ({side} px)", v, ge=16, le=MAX_IMAGE_SIDE_PX)
        check_range("sample.n_points", self.n_points, ge=1, le=MAX_POINTS)
        check_range("sample.sat_size_px", self.sat_size_px, ge=16, le=MAX_SAT_SIZE_PX)
        check_range("sample.min_depth_m", self.min_depth_m, ge=0)
        if not self.min_depth_m < self.max_depth_m:
            raise ConfigError(
                f"sample.min_depth_m: must be < max_depth_m ({self.max_depth_m:g}), "
                f"got {self.min_depth_m!r}"
            )
        check_range("sample.crop_jitter_m", self.crop_jitter_m, ge=0, le=100)


def frame_key(ids: dict[str, Any]) -> str:
    """The key a frame's random draws are seeded from: ``ids["key"]`` (loaders put the split
    line's ``<date>/<drive>/<frame>.png`` there), else ``k=v`` pairs of ``ids`` sorted by key."""
    if "key" in ids:
        return str(ids["key"])
    return "/".join(f"{k}={ids[k]}" for k in sorted(ids))


def _matrix(x: Any, shape: tuple[int, int], name: str, where: str) -> np.ndarray:
    a = np.asarray(x.detach().cpu() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise DataError(f"{where}: {name} must be a finite {shape} matrix, got shape {a.shape}")
    return a


def _chw_float(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (3, H, W) float32 in [0, 1] (numpy does it several times faster)."""
    chw = np.ascontiguousarray(image.transpose(2, 0, 1)).astype(np.float32)
    chw *= np.float32(1.0 / 255.0)
    return torch.from_numpy(chw)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize an (H, W, C) image to ``size = (w, h)`` (area filter when shrinking)."""
    h0, w0 = image.shape[:2]
    w, h = int(size[0]), int(size[1])
    if (w, h) == (w0, h0):
        return image
    interp = cv2.INTER_AREA if w < w0 and h < h0 else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp)


def valid_point_mask(
    p_cam: np.ndarray,
    camera: Camera,
    T_cam2level: np.ndarray,
    pose_gt: np.ndarray,
    proj: SatelliteProjection,
    min_depth_m: float,
    max_depth_m: float,
) -> np.ndarray:
    """(M,) bool: depth in range, inside the image, inside the satellite crop at ``pose_gt``.

    ``p_cam`` (M, 3) points in the camera frame (computed in its dtype); ``T_cam2level``
    (4, 4) camera -> levelled IMU frame (``Ry(pitch) Rx(roll) T_cam2imu``); ``pose_gt`` (3,)
    (east, north, yaw) in the crop's local frame. The tests run cheapest first, each on the
    survivors of the previous.
    """
    z = p_cam[:, 2]
    idx = np.flatnonzero((z >= min_depth_m) & (z <= max_depth_m))
    w, h, fx, fy, cx, cy = camera.data.double().tolist()
    q = p_cam[idx]
    u = q[:, 0] / q[:, 2] * fx + cx
    v = q[:, 1] / q[:, 2] * fy + cy
    keep = (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    idx, q = idx[keep], q[keep]
    p_level = q @ T_cam2level[:3, :3].T.astype(q.dtype) + T_cam2level[:3, 3].astype(q.dtype)
    uv = np.asarray(body_to_sat_uv(p_level, np.asarray(pose_gt, np.float64), proj.double()))
    size = proj.size.double().numpy()
    inside = np.all((uv >= 0.0) & (uv <= size - 1.0), axis=1)  # = SatelliteProjection.valid
    out = np.zeros(len(p_cam), dtype=bool)
    out[idx[inside]] = True
    return out


@dataclass(frozen=True)
class RawFrame:
    """One frame as a loader reads it, before it becomes a :class:`Sample`."""

    image_rgb: np.ndarray  # (H, W, 3) uint8 RGB
    K: np.ndarray  # (3, 3) intrinsics of that image
    points_velo: np.ndarray  # (M, 4) float32 raw scan x, y, z, reflectance ((M, 3) accepted)
    T_velo2cam: np.ndarray  # (4, 4) scan frame -> camera
    T_cam2imu: np.ndarray  # (4, 4)
    lat: float  # deg, OXTS packet
    lon: float  # deg
    roll: float  # rad
    pitch: float  # rad
    yaw: float  # rad
    sat: SatCrop  # a satellite crop around the frame
    timestamp: float  # POSIX s
    ids: dict[str, Any]  # copied into the sample


class _Checked(NamedTuple):
    """The arrays of a raw frame, validated."""

    image: np.ndarray
    K: np.ndarray
    T_velo2cam: np.ndarray
    T_cam2imu: np.ndarray
    points: np.ndarray
    sat_image: np.ndarray


def build_sample(
    frame: RawFrame,
    cfg: SampleConfig,
    *,
    init_offset: tuple[float, float, float] | None = None,
    rng: np.random.Generator | None = None,
    init_latlon_yaw: tuple[float, float, float] | None = None,
) -> Sample:
    """Assemble a :class:`Sample` (see the module docstring for the chain).

    ``frame`` holds the raw pieces (``RawFrame``); its ``ids`` are copied into the sample
    (with ``n_valid_points``, ``init_offset`` and ``sat_source`` added). ``init_offset`` =
    (d_lat_m, d_lon_m, d_yaw_rad), default drawn from ``frame_key(ids)`` and ``cfg.init``.
    ``rng`` overrides the per-frame seeded point sampling (e.g. a fresh draw per training
    epoch).

    ``init_latlon_yaw = (lat_deg, lon_deg, yaw_rad)`` gives the prior directly (the sequential
    localizer's prediction) instead of an offset from the truth; the points are then tested
    against the satellite crop at that prior, not at the true pose, so that the truth chooses
    nothing the localizer sees (``init_offset`` is then recorded as the prior's offset).
    """
    key = frame_key(frame.ids)
    arr = _checked(frame, cfg, f"frame {key}")
    img, camera = _image_and_camera(arr.image, arr.K, cfg)
    # 2-3. points in camera / levelled IMU frames and the true pose
    p_cam = _points_in_camera(arr.points, arr.T_velo2cam)
    T_c2l = _cam_to_level(frame.roll, frame.pitch, arr.T_cam2imu)
    pose_gt_np = _pose_in_crop(frame.sat, frame.lat, frame.lon, frame.yaw)
    pose_valid_np = pose_gt_np
    if init_latlon_yaw is not None:
        pose_valid_np = _pose_in_crop(frame.sat, *init_latlon_yaw)
    ok = valid_point_mask(
        p_cam, camera, T_c2l, pose_valid_np, frame.sat.proj, cfg.min_depth_m, cfg.max_depth_m
    )
    valid = np.flatnonzero(ok)
    gen = rng if rng is not None else frame_rng(key, cfg.init.seed, stream=1)
    chosen, mask = _choose_points(p_cam, valid, int(cfg.n_points), gen)
    pose_gt, pose_init, offset = _poses(pose_gt_np, pose_valid_np, key, cfg, init_offset,
                                        init_latlon_yaw is not None)  # fmt: skip
    out_ids = dict(frame.ids)
    out_ids.setdefault("key", key)
    out_ids["n_valid_points"] = int(len(valid))
    out_ids["init_offset"] = offset
    out_ids["sat_source"] = frame.sat.source
    f32 = torch.float32
    return Sample(
        image=_chw_float(img),
        camera=camera.to(f32),
        points_cam=torch.from_numpy(chosen).to(f32),
        points_mask=torch.from_numpy(mask),
        satellite=_chw_float(arr.sat_image),
        sat_proj=frame.sat.proj.to(f32),
        sat_center_latlon=torch.tensor(frame.sat.center_latlon, dtype=torch.float64),
        T_cam2imu=Pose.from_4x4(torch.from_numpy(arr.T_cam2imu)).to(f32),
        roll_pitch=torch.tensor([float(frame.roll), float(frame.pitch)], dtype=f32),
        pose_gt=pose_gt.to(f32),
        pose_init=pose_init.to(f32),
        timestamp=torch.tensor(float(frame.timestamp), dtype=torch.float64),
        ids=out_ids,
    )


def _checked(frame: RawFrame, cfg: SampleConfig, where: str) -> _Checked:
    """The frame's arrays, or a DataError naming the frame and what is wrong."""
    img = np.asarray(frame.image_rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise DataError(f"{where}: image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    K = _matrix(frame.K, (3, 3), "K", where)
    T_v2c = _matrix(frame.T_velo2cam, (4, 4), "T_velo2cam", where)
    T_c2i = _matrix(frame.T_cam2imu, (4, 4), "T_cam2imu", where)
    pts = np.asarray(frame.points_velo)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise DataError(f"{where}: points must be (M, 4) or (M, 3), got shape {pts.shape}")
    sat_img = np.asarray(frame.sat.image)
    if sat_img.ndim != 3 or sat_img.shape[2] != 3 or sat_img.shape[0] != sat_img.shape[1]:
        raise DataError(
            f"{where}: satellite crop ({frame.sat.source}) must be (S, S, 3), got {sat_img.shape}"
        )
    if cfg.n_points < 1:
        raise ValueError(f"SampleConfig.n_points must be >= 1, got {cfg.n_points}")
    return _Checked(img, K, T_v2c, T_c2i, pts, sat_img)


def _image_and_camera(
    img: np.ndarray, K: np.ndarray, cfg: SampleConfig
) -> tuple[np.ndarray, Camera]:
    """1. The image, resized to ``cfg.image_size`` if set, and its camera."""
    h0, w0 = img.shape[:2]
    camera = Camera.from_K(torch.as_tensor(K), float(w0), float(h0))
    if cfg.image_size is not None and tuple(cfg.image_size) != (w0, h0):
        w, h = (int(v) for v in cfg.image_size)
        img = resize_image(img, (w, h))
        camera = camera.scale(torch.tensor([w / w0, h / h0], dtype=camera.dtype))
    return img, camera


def _points_in_camera(pts: np.ndarray, T_v2c: np.ndarray) -> np.ndarray:
    """The finite scan points in the camera frame, float32 as the scan itself: ~1e-5 m at
    120 m, and several times faster than float64."""
    xyz = np.ascontiguousarray(pts[:, :3], dtype=np.float32)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    return xyz @ T_v2c[:3, :3].T.astype(np.float32) + T_v2c[:3, 3].astype(np.float32)


def _cam_to_level(roll: float, pitch: float, T_c2i: np.ndarray) -> np.ndarray:
    """(4, 4) camera -> levelled IMU frame: ``Ry(pitch) Rx(roll) T_cam2imu``."""
    T_c2l = np.eye(4)
    R_level = np.asarray(euler_zyx_to_R(float(roll), float(pitch), 0.0), np.float64)
    T_c2l[:3, :3] = R_level @ T_c2i[:3, :3]
    T_c2l[:3, 3] = R_level @ T_c2i[:3, 3]
    return T_c2l


def _pose_in_crop(sat: SatCrop, lat: float, lon: float, yaw: float) -> np.ndarray:
    """(east, north, yaw) of a GPS position and heading in the crop's local frame."""
    en = np.asarray(sat.local_frame().to_local(float(lat), float(lon)), np.float64)[:2]
    return np.array([en[0], en[1], float(yaw)], np.float64)


def _choose_points(
    p_cam: np.ndarray, valid: np.ndarray, n: int, gen: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """4. ``n`` valid points drawn without replacement, or all of them repeated as padding
    (``(0, 0, 10)`` m when there are none); the mask marks the real ones."""
    mask = np.zeros(n, dtype=bool)
    if len(valid) >= n:
        chosen = p_cam[gen.choice(valid, size=n, replace=False)]
        mask[:] = True
    elif len(valid) > 0:
        chosen = np.resize(p_cam[valid], (n, 3))
        mask[: len(valid)] = True
    else:
        chosen = np.tile(np.asarray(PAD_POINT_CAM, np.float32), (n, 1))
    return chosen, mask


def _poses(
    pose_gt_np: np.ndarray,
    pose_prior_np: np.ndarray,
    key: str,
    cfg: SampleConfig,
    init_offset: tuple[float, float, float] | None,
    prior_given: bool,
) -> tuple[MapPose, MapPose, tuple[float, float, float]]:
    """5. (pose_gt, pose_init, its offset (d_lat_m, d_lon_m, d_yaw_rad) from the truth): the
    given prior, or the truth moved by ``init_offset`` (default drawn from the frame key)."""
    pose_gt = MapPose(torch.tensor(pose_gt_np, dtype=torch.float64))
    if prior_given:
        pose_init = MapPose(torch.tensor(pose_prior_np, dtype=torch.float64))
        err = pose_errors(pose_init, pose_gt)
        d_lat = float(err["lateral"])
        d_lon = float(err["longitudinal"])
        d_yaw = float(np.radians(float(err["yaw_deg"])))
    else:
        if init_offset is None:
            init_offset = sample_init_offset(key, cfg.init)
        d_lat, d_lon, d_yaw = (float(v) for v in init_offset)
        pose_init = apply_offset(pose_gt, d_lat, d_lon, d_yaw)
    return pose_gt, pose_init, (d_lat, d_lon, d_yaw)


__all__ = [
    "PAD_POINT_CAM",
    "RawFrame",
    "SampleConfig",
    "build_sample",
    "frame_key",
    "resize_image",
    "valid_point_mask",
]

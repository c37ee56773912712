"""KISS-ICP LiDAR odometry over raw (motion-distorted) velodyne scans.

The only module of the project that imports kiss_icp. Scans are deskewed by KISS-ICP with the
per-point KITTI timestamps (fraction of the 10 Hz sweep, 0.5 * (-atan2(y, x) / pi + 1)).

KISS-ICP deskews a scan to the end of its sweep (time fraction 1), so its pose is the sensor's
at the sweep's end; a KITTI frame's time (the camera's trigger, the OXTS packet, the synthetic
world's ``t_mid``) is when the LiDAR faces forward, mid-sweep (fraction 0.5). Left so, the
odometry leads the frame by half a sweep (50 ms: measured on the synthetic drives, its yaw minus
the truth's was 0.050 s times the yaw rate, which the fused yaw kept at turns). :meth:`KissOdometry.
register` returns the pose at ``KissConfig.pose_time_frac`` of the sweep instead: the end pose
moved back along KISS-ICP's own constant-velocity motion (:func:`pose_along_motion`).

:func:`planar_deltas` turns the scan poses ``T_velo2odom`` into the vehicle's planar motion
between frames: the relative motion of the IMU frame ``T_imu_prev->imu_cur = T_velo2imu
T_velo2odom_prev^-1 T_velo2odom_cur T_velo2imu^-1`` is expressed in the levelled frame of the
earlier pose (its roll and pitch from the IMU removed, yaw kept), which gives the step
``(dx_m forward, dy_m left, dyaw_rad)`` of a ``gtsam.Pose2`` / ``MapPose.compose``. With the
levelled frames ``R_lvl = Ry(pitch) Rx(roll)``, ``M = R_lvl_prev R_rel = Rz(dyaw) R_lvl_cur``
exactly, so ``dyaw`` is the ZYX yaw of ``M``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_THREADS = 1024
"""The most KISS-ICP registration threads (``kiss.max_threads``; more than any machine has)."""


@dataclass
class KissConfig:
    """KISS-ICP settings (see kiss_icp.config)."""

    max_range_m: float = 100.0  # m, points farther away are dropped
    min_range_m: float = 2.5  # m, points closer are dropped (ego vehicle)
    voxel_size_m: float | None = None  # m, default max_range / 100 (KISS-ICP's rule)
    deskew: bool = True
    max_points_per_voxel: int = 20
    max_threads: int = 0  # 0 = all cores
    # seed KISS-ICP's constant-velocity model (deskew and prediction of the first scans) with
    # the first frame's OXTS velocity and yaw rate, where the drive has OXTS; otherwise it
    # starts at rest, and a drive that starts moving loses its first steps (and degrees of
    # yaw where the scene has little structure)
    seed_from_oxts: bool = False
    # m, points lower than this in the velodyne frame are dropped before registration (null:
    # none): on flat open ground the scan's rings move with the sensor and pull ICP to rest
    min_z_m: float | None = None
    # sweep fraction (0 start, 1 end) of the frame's time, where the returned pose is: 0.5 the
    # KITTI frame (the LiDAR faces forward at the camera's trigger); 1.0 KISS-ICP's own pose
    pose_time_frac: float = 0.5

    def __post_init__(self) -> None:
        from sibcl_fg.config import ConfigError, check_range

        check_range("max_range_m", self.max_range_m, gt=0)
        check_range("min_range_m", self.min_range_m, ge=0)
        if self.min_range_m >= self.max_range_m:
            raise ConfigError(
                f"min_range_m: must be < max_range_m ({self.max_range_m:g}), "
                f"got {self.min_range_m!r}"
            )
        check_range("voxel_size_m", self.voxel_size_m, gt=0, none_ok=True)
        check_range("min_z_m", self.min_z_m, ge=-1000, le=1000, none_ok=True)
        check_range("max_points_per_voxel", self.max_points_per_voxel, ge=1)
        check_range("max_threads", self.max_threads, ge=0, le=MAX_THREADS)
        check_range("pose_time_frac", self.pose_time_frac, ge=0, le=1)


SWEEP_S = 0.1
"""s: the frame interval KISS-ICP's constant-velocity model is per (a 10 Hz velodyne)."""

OXTS_VF, OXTS_VL, OXTS_VU, OXTS_WU = 8, 9, 10, 22
"""Indices of the forward, leftward, upward velocity (m/s) and the yaw rate (rad/s) in a
KITTI OXTS packet."""


def oxts_motion_velo(oxts: np.ndarray, T_velo2imu: np.ndarray, dt_s: float = SWEEP_S) -> np.ndarray:
    """The velodyne's motion (4, 4) over ``dt_s`` at the OXTS packet's velocity and yaw rate,
    in the velodyne frame of the earlier pose (KISS-ICP's ``last_delta``): the IMU moves by
    ``D_imu = [Rz(wu dt) | (vf, vl, vu) dt]`` (roll and pitch neglected) and the velodyne by
    ``T_velo2imu^-1 D_imu T_velo2imu``."""
    o = np.asarray(oxts, np.float64)
    yaw = o[OXTS_WU] * dt_s
    c, s = np.cos(yaw), np.sin(yaw)
    D = np.eye(4)
    D[:2, :2] = [[c, -s], [s, c]]
    D[:3, 3] = o[[OXTS_VF, OXTS_VL, OXTS_VU]] * dt_s
    T = np.asarray(T_velo2imu, np.float64)
    out = np.linalg.inv(T) @ D @ T
    # a calibration's rotation is orthonormal only to its printed digits; KISS-ICP (Sophus)
    # aborts on a rotation that is not orthonormal to ~1e-10: project onto SO(3)
    U, _, Vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def drop_low_points(
    points_xyz: np.ndarray, time_frac: np.ndarray, min_z_m: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """The points (and their sweep times) at or above ``min_z_m`` in the velodyne frame (all
    of them when None), contiguous as KISS-ICP wants them."""
    if min_z_m is None:
        return points_xyz, time_frac
    keep = points_xyz[:, 2] >= min_z_m
    return np.ascontiguousarray(points_xyz[keep]), np.ascontiguousarray(time_frac[keep])


def _R_level(roll_pitch: np.ndarray) -> np.ndarray:
    """(N, 3, 3) Ry(pitch) Rx(roll) of (N, 2) (roll, pitch) in rad."""
    r, p = roll_pitch[:, 0], roll_pitch[:, 1]
    cr, sr, cp, sp = np.cos(r), np.sin(r), np.cos(p), np.sin(p)
    z, o = np.zeros_like(r), np.ones_like(r)
    Rx = np.stack([o, z, z, z, cr, -sr, z, sr, cr], -1).reshape(-1, 3, 3)
    Ry = np.stack([cp, z, sp, z, o, z, -sp, z, cp], -1).reshape(-1, 3, 3)
    return Ry @ Rx


def planar_deltas(
    T_velo2odom: np.ndarray,
    T_velo2imu: np.ndarray,
    roll_pitch: np.ndarray | None = None,
) -> np.ndarray:
    """Planar steps ``(N - 1, 3)`` = (dx_m, dy_m, dyaw_rad) between consecutive scan poses.

    ``T_velo2odom`` (N, 4, 4) scan poses from :class:`KissOdometry` (or any odometry of the
    velodyne frame); ``T_velo2imu`` (4, 4) the calibration; ``roll_pitch`` (N, 2) rad of the
    IMU per frame (None: level). Vectorised over frames; see the module docstring.
    """
    T = np.asarray(T_velo2odom, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_velo2odom must be (N, 4, 4), got {T.shape}")
    n = len(T)
    if n < 2:
        return np.zeros((0, 3))
    rp = np.zeros((n, 2)) if roll_pitch is None else np.asarray(roll_pitch, np.float64)
    if rp.shape != (n, 2):
        raise ValueError(f"roll_pitch must be ({n}, 2), got {rp.shape}")
    A = np.asarray(T_velo2imu, np.float64)
    A_inv = np.linalg.inv(A)
    T_imu = A[None] @ T @ A_inv[None]  # T_imu2odom' of every frame (any fixed odom frame)
    R0, t0 = T_imu[:-1, :3, :3], T_imu[:-1, :3, 3]
    R1, t1 = T_imu[1:, :3, :3], T_imu[1:, :3, 3]
    R_rel = np.swapaxes(R0, -1, -2) @ R1
    t_rel = np.einsum("nji,nj->ni", R0, t1 - t0)
    L = _R_level(rp[:-1])
    M = L @ R_rel
    d = np.einsum("nij,nj->ni", L, t_rel)
    dyaw = np.arctan2(M[:, 1, 0], M[:, 0, 0])
    return np.stack([d[:, 0], d[:, 1], dyaw], -1)


# numpy SE(3) exp / log of one pose: geometry.pose has the batched torch twins (skew, so3_exp),
# but this module stays free of torch (its odometry process needs numpy and kiss_icp only)
def _hat(w: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _so3_coefs(theta: float) -> tuple[float, float, float]:
    """sin(t) / t, (1 - cos t) / t^2, (t - sin t) / t^3 (Taylor series near 0)."""
    if theta < 1e-4:
        t2 = theta * theta
        return 1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    return (math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta**2,
            (theta - math.sin(theta)) / theta**3)  # fmt: skip


def se3_log(T: np.ndarray) -> np.ndarray:
    """The twist (6,) = (v, w) of a rigid motion (4, 4): ``T = exp([w]x, v)`` (rotations
    below pi)."""
    R, t = np.asarray(T, np.float64)[:3, :3], np.asarray(T, np.float64)[:3, 3]
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    # atan2(|sin|, cos) as geometry.pose.rotation_angle: accurate for small angles, unlike acos
    theta = math.atan2(float(np.linalg.norm(vee)) / 2.0, (float(np.trace(R)) - 1.0) / 2.0)
    a, b, _ = _so3_coefs(theta)
    w = vee / (2.0 * a)  # (R - R^T) / 2 = sin(t) [u]x
    W = _hat(w)
    # V^-1 = I - W / 2 + (1 - a / (2 b)) / t^2 W^2 (series 1 / 12 near 0)
    k = 1.0 / 12.0 + theta**2 / 720.0 if theta < 1e-4 else (1.0 - a / (2.0 * b)) / theta**2
    v = (np.eye(3) - 0.5 * W + k * W @ W) @ t
    return np.concatenate([v, w])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """The rigid motion (4, 4) of a twist (6,) = (v, w) (:func:`se3_log`'s inverse)."""
    v, w = np.asarray(xi, np.float64)[:3], np.asarray(xi, np.float64)[3:]
    theta = float(np.linalg.norm(w))
    a, b, c = _so3_coefs(theta)
    W = _hat(w)
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * W + b * W @ W
    T[:3, 3] = (np.eye(3) + b * W + c * W @ W) @ v
    return T


def pose_along_motion(T_end: np.ndarray, T_motion: np.ndarray, s: float) -> np.ndarray:
    """The pose ``T_end exp(s log(T_motion))`` (4, 4): ``T_end`` moved by ``s`` of the
    constant-velocity motion ``T_motion`` (the motion of one frame, in the frame of the earlier
    pose, as KISS-ICP's ``last_delta``); ``s = -1`` gives the pose a frame before."""
    if s == 0.0:
        return np.array(T_end, np.float64)
    return np.asarray(T_end, np.float64) @ se3_exp(s * se3_log(T_motion))


def kitti_time_frac(points_xyz: np.ndarray) -> np.ndarray:
    """Per-point time within the sweep in [0, 1] from the azimuth, as KISS-ICP does for KITTI."""
    return 0.5 * (-np.arctan2(points_xyz[:, 1], points_xyz[:, 0]) / np.pi + 1.0)


class KissOdometry:
    """Incremental KISS-ICP: `register(points, time_frac)` returns T_velo2odom of the scan."""

    def __init__(self, cfg: KissConfig | None = None) -> None:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP

        self.cfg = cfg or KissConfig()
        kcfg = load_config(None)  # plain KISSConfig() leaves voxel_size None and crashes
        kcfg.data.max_range = self.cfg.max_range_m
        kcfg.data.min_range = self.cfg.min_range_m
        kcfg.data.deskew = self.cfg.deskew
        kcfg.mapping.voxel_size = (
            self.cfg.voxel_size_m
            if self.cfg.voxel_size_m is not None
            else self.cfg.max_range_m / 100.0
        )
        kcfg.mapping.max_points_per_voxel = self.cfg.max_points_per_voxel
        kcfg.registration.max_num_threads = self.cfg.max_threads
        self._icp = KissICP(kcfg)
        self.n_registered = 0
        self._seeded = False
        self._first_end: np.ndarray | None = None  # the first scan's end pose, when unseeded
        self._C = np.eye(4)  # left correction of the poses after an unseeded first scan

    def seed_motion(self, T_delta_velo: np.ndarray) -> None:
        """Start the constant-velocity model at ``T_delta_velo`` (4, 4, the velodyne's motion
        per frame, e.g. :func:`oxts_motion_velo`) instead of at rest; before the first scan
        only (later the model is KISS-ICP's own)."""
        if self.n_registered:
            raise RuntimeError("seed_motion: scans were registered already")
        T = np.asarray(T_delta_velo, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"seed_motion: expected a finite (4, 4) motion, got {T.shape}")
        self._icp.last_delta = T.copy()
        self._seeded = True

    def register(self, points_xyz: np.ndarray, time_frac: np.ndarray | None = None) -> np.ndarray:
        """Register one scan (N, 3) in the velodyne frame; return its pose T_velo2odom (4, 4)
        at ``pose_time_frac`` of the sweep (module docstring). Without a seeded motion the
        first scan's pose is its sweep's end and the later ones are moved so that the first
        step, too, runs between the frames' times (at the second sweep's motion)."""
        pts = np.ascontiguousarray(points_xyz[:, :3], dtype=np.float64)
        if time_frac is None:
            time_frac = kitti_time_frac(pts)
        pts, time_frac = drop_low_points(pts, np.asarray(time_frac), self.cfg.min_z_m)
        self._icp.register_frame(pts, np.ascontiguousarray(time_frac, dtype=np.float64))
        self.n_registered += 1
        # KISS-ICP's pose is the sweep's end; the sweep's motion is its new last_delta
        s = self.cfg.pose_time_frac - 1.0
        end, motion = self._icp.last_pose, self._icp.last_delta
        if self.n_registered == 1 and not self._seeded:
            # no motion known for the first sweep: its pose is the sweep's end; the second
            # sweep's motion moves every later pose so that the first step runs between the
            # two frames' times as the others do (C = E exp(-s xi) E^-1: the odometry frame
            # is KISS-ICP's turned about the first pose, relative poses are unchanged)
            self._first_end = end.copy()
            return end.copy()
        if self.n_registered == 2 and self._first_end is not None:
            E = self._first_end
            self._C = E @ se3_exp(-s * se3_log(motion)) @ np.linalg.inv(E)
        return self._C @ pose_along_motion(end, motion, s)

"""The continuous trajectory of a drive: arc length s(t) piecewise quadratic (constant
acceleration between knots), path and attitude C1 cubic Hermite splines in s, the IMU
``IMU_HEIGHT_M`` above the ground contact along the body's z axis; and the `Drive` record that
carries the frame poses with it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sibcl_fg.data.calib import IMU_HEIGHT_M


# ============================================================================ rotations
def _euler_to_R(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), (M, 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty((len(roll), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def _R_to_euler(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pitch = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 0, 0], R[:, 1, 0]))
    return np.arctan2(R[:, 2, 1], R[:, 2, 2]), pitch, np.arctan2(R[:, 1, 0], R[:, 0, 0])


def _hermite(y: np.ndarray, dy: np.ndarray, ds: float, s: np.ndarray) -> np.ndarray:
    """C1 cubic Hermite interpolation of knots y (K, ...) with slopes dy at uniform spacing ds."""
    k_max = len(y) - 2
    q = np.clip(s / ds, 0.0, k_max + 1.0)
    k = np.minimum(np.floor(q).astype(np.int64), k_max)
    u = q - k
    u2, u3 = u * u, u * u * u
    shape = (-1,) + (1,) * (y.ndim - 1)
    h00 = (2 * u3 - 3 * u2 + 1).reshape(shape)
    h10 = (u3 - 2 * u2 + u).reshape(shape)
    h01 = (-2 * u3 + 3 * u2).reshape(shape)
    h11 = (u3 - u2).reshape(shape)
    return h00 * y[k] + h10 * ds * dy[k] + h01 * y[k + 1] + h11 * ds * dy[k + 1]


def gauss_smooth(y: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with linear extrapolation at both ends."""
    if sigma_samples <= 0 or len(y) < 3:
        return y.copy()
    r = int(math.ceil(3 * sigma_samples))
    x = np.arange(-r, r + 1)
    w = np.exp(-0.5 * (x / sigma_samples) ** 2)
    w /= w.sum()
    y2 = y.reshape(len(y), -1)
    d0 = y2[1] - y2[0]
    d1 = y2[-1] - y2[-2]
    pre = y2[0] - d0 * np.arange(r, 0, -1)[:, None]
    post = y2[-1] + d1 * np.arange(1, r + 1)[:, None]
    yp = np.concatenate([pre, y2, post])
    out = np.stack([np.convolve(yp[:, j], w, mode="valid") for j in range(y2.shape[1])], -1)
    return out.reshape(y.shape)


# ============================================================================ trajectory
@dataclass
class DrivePath:
    """The continuous trajectory: knots along arc length and a constant-acceleration clock."""

    ds: float  # m, knot spacing
    knots: np.ndarray  # (K, 6): x, y, ground z, roll, pitch, yaw (unwrapped)
    slopes: np.ndarray  # (K, 6): d/ds of the knots
    seg_t: np.ndarray  # (S,) s, path time at the start of each clock segment
    seg_s: np.ndarray  # (S,) m, arc length at the start
    seg_v: np.ndarray  # (S,) m/s, speed at the start
    seg_a: np.ndarray  # (S,) m/s^2, constant acceleration within the segment
    t_offset: float  # s, world time = path time + t_offset
    imu_height_m: float = IMU_HEIGHT_M

    @property
    def t_range(self) -> tuple[float, float]:
        """World-time interval covered by the trajectory."""
        end = self.seg_t[-1] if len(self.seg_t) else 0.0
        return self.t_offset, self.t_offset + float(end)

    def s_v(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tp = np.clip(np.asarray(t_s, np.float64) - self.t_offset, 0.0, self.seg_t[-1])
        i = np.clip(np.searchsorted(self.seg_t, tp, side="right") - 1, 0, len(self.seg_t) - 2)
        tau = tp - self.seg_t[i]
        s = self.seg_s[i] + self.seg_v[i] * tau + 0.5 * self.seg_a[i] * tau * tau
        return s, self.seg_v[i] + self.seg_a[i] * tau

    def poses(self, t_s: np.ndarray) -> np.ndarray:
        s, _ = self.s_v(t_s)
        st = _hermite(self.knots, self.slopes, self.ds, s)
        R = _euler_to_R(st[:, 3], st[:, 4], st[:, 5])
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, :3] = R
        T[:, 0, 3] = st[:, 0]
        T[:, 1, 3] = st[:, 1]
        T[:, 2, 3] = st[:, 2]
        T[:, :3, 3] += R[:, :, 2] * self.imu_height_m
        return T


@dataclass
class Drive:
    """One recording: frame times and IMU poses, plus the continuous trajectory behind them."""

    name: str
    timestamps_s: np.ndarray  # (N,) s, world clock
    T_imu2enu: np.ndarray  # (N, 4, 4) float64, frame poses
    speed_mps: np.ndarray  # (N,) m/s, forward speed
    path: DrivePath | None = field(default=None, repr=False)
    route_edges: list[int] = field(default_factory=list)  # RoadGraph edge indices driven
    stops_s: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) world t

    _FD_H = 0.005  # s, finite-difference step

    def pose_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 4, 4) T_imu2enu at world times t_s (valid in [t0 - 0.1, t_end + 0.1])."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        if self.path is not None:
            return self.path.poses(t)
        return _interp_frames(self.timestamps_s, self.T_imu2enu, t)

    def velocity_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) m/s, world-frame (ENU) velocity of the IMU."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        h = self._FD_H
        return (self.pose_at(t + h)[:, :3, 3] - self.pose_at(t - h)[:, :3, 3]) / (2 * h)

    def acceleration_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) m/s^2, world-frame (ENU) kinematic acceleration of the IMU (no gravity)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        h = 2 * self._FD_H
        p0 = self.pose_at(t - h)[:, :3, 3]
        p1 = self.pose_at(t)[:, :3, 3]
        p2 = self.pose_at(t + h)[:, :3, 3]
        return (p2 - 2 * p1 + p0) / (h * h)

    def angular_rate_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) rad/s, body-frame angular rate (R^T dR/dt = [w]x)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        h = self._FD_H
        Ra = self.pose_at(t - h)[:, :3, :3]
        Rb = self.pose_at(t + h)[:, :3, :3]
        M = np.einsum("nji,njk->nik", Ra, Rb)
        w = 0.5 * np.stack(
            [M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1
        )
        sin = np.linalg.norm(w, axis=1, keepdims=True)
        cos = (np.trace(M, axis1=1, axis2=2)[:, None] - 1) / 2
        ang = np.arctan2(sin, cos)
        scale = np.where(sin > 1e-12, ang / np.maximum(sin, 1e-300), 1.0)
        return w * scale / (2 * h)


def _interp_frames(ts: np.ndarray, T: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Fallback pose interpolation between frames (linear position and Euler angles)."""
    roll, pitch, yaw = _R_to_euler(T[:, :3, :3])
    yaw = np.unwrap(yaw)
    f = [np.interp(t, ts, v) for v in (roll, pitch, yaw)]
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = _euler_to_R(*f)
    for j in range(3):
        out[:, j, 3] = np.interp(t, ts, T[:, j, 3])
    return out

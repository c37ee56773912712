"""Simulated OXTS RT3003 packets (KITTI `oxts/data/*.txt`) from a drive's true trajectory.

All 30 fields of KITTI's `dataformat.txt` (:data:`OXTS_FIELDS`):

* ``lat, lon, alt, roll, pitch, yaw``: the true pose ``T_imu2enu`` through
  :func:`~sibcl_fg.geometry.geodesy.poses_to_oxts_latlon` (the exact inverse of the devkit's
  ``oxts_to_poses``), plus an optional slowly varying GPS position error (``gps_noise_m``).
* ``vn, ve``: world velocity north / east. ``vf, vl, vu``: the world velocity in the vehicle's
  heading frame (forward / left parallel to the earth surface, up perpendicular to it), i.e. the
  world velocity rotated by ``-yaw`` only.
* ``ax, ay, az``: specific force in the body axes (x front, y left, z top): the world
  acceleration plus the reaction to gravity, ``R^T (a + (0, 0, g))``, so ``az ~ 9.81`` at rest
  (the real packets read ~10.2). ``af, al, au``: the same specific force in the heading frame.
* ``wx, wy, wz``: body angular rates; ``wf, wl, wu``: the rates in the heading frame.
* ``pos_accuracy, vel_accuracy, navstat, numsats, posmode, velmode, orimode``: plausible RTK
  values as in the real 2011_09_26 logs (~0.027 m, ~0.012 m/s, 4, 7-11 satellites, mode 6 =
  RTK integer; worse modes when a GPS error is simulated).

Text format: every number is written like the real files, ``%.14g`` (14 significant digits:
1e-12 deg of latitude, ~1e-7 m), the status fields as integers, one line per file with a
trailing newline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.geometry.geodesy import OXTS_FIELDS, LocalFrame, poses_to_oxts_latlon
from sibcl_fg.io import atomic_write_text

GRAVITY_MPS2 = 9.81
"""Gravity used for the specific force (m/s^2)."""

# The real KITTI `oxts/dataformat.txt` (2011_09_26 raw data), byte for byte, typo included.
KITTI_OXTS_DATAFORMAT = (
    "lat:   latitude of the oxts-unit (deg)\n"
    "lon:   longitude of the oxts-unit (deg)\n"
    "alt:   altitude of the oxts-unit (m)\n"
    "roll:  roll angle (rad),    0 = level, positive = left side up,      range: -pi   .. +pi\n"
    "pitch: pitch angle (rad),   0 = level, positive = front down,        range: -pi/2 .. +pi/2\n"
    "yaw:   heading (rad),       0 = east,  positive = counter clockwise, range: -pi   .. +pi\n"
    "vn:    velocity towards north (m/s)\n"
    "ve:    velocity towards east (m/s)\n"
    "vf:    forward velocity, i.e. parallel to earth-surface (m/s)\n"
    "vl:    leftward velocity, i.e. parallel to earth-surface (m/s)\n"
    "vu:    upward velocity, i.e. perpendicular to earth-surface (m/s)\n"
    "ax:    acceleration in x, i.e. in direction of vehicle front (m/s^2)\n"
    "ay:    acceleration in y, i.e. in direction of vehicle left (m/s^2)\n"
    "ay:    acceleration in z, i.e. in direction of vehicle top (m/s^2)\n"
    "af:    forward acceleration (m/s^2)\n"
    "al:    leftward acceleration (m/s^2)\n"
    "au:    upward acceleration (m/s^2)\n"
    "wx:    angular rate around x (rad/s)\n"
    "wy:    angular rate around y (rad/s)\n"
    "wz:    angular rate around z (rad/s)\n"
    "wf:    angular rate around forward axis (rad/s)\n"
    "wl:    angular rate around leftward axis (rad/s)\n"
    "wu:    angular rate around upward axis (rad/s)\n"
    "pos_accuracy:  velocity accuracy (north/east in m)\n"
    "vel_accuracy:  velocity accuracy (north/east in m/s)\n"
    "navstat:       navigation status (see navstat_to_string)\n"
    "numsats:       number of satellites tracked by primary GPS receiver\n"
    "posmode:       position mode of primary GPS receiver (see gps_mode_to_string)\n"
    "velmode:       velocity mode of primary GPS receiver (see gps_mode_to_string)\n"
    "orimode:       orientation mode of primary GPS receiver (see gps_mode_to_string)\n"
)

_IDX = {name: i for i, name in enumerate(OXTS_FIELDS)}
_INT_FIELDS = tuple(range(_IDX["navstat"], len(OXTS_FIELDS)))


@dataclass(frozen=True)
class ImuNoise:
    """White sensor noise (1 sigma) added to the velocity, acceleration and rate fields."""

    vel_mps: float = 0.01  # m/s
    accel_mps2: float = 0.03  # m/s^2
    gyro_rps: float = 0.0005  # rad/s


NO_IMU_NOISE = ImuNoise(0.0, 0.0, 0.0)


def _heading_rot(yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations Rz(yaw): heading frame (forward, left, up) -> ENU."""
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1] = c, -s
    R[:, 1, 0], R[:, 1, 1] = s, c
    R[:, 2, 2] = 1.0
    return R


def _gauss_markov(
    rng: np.random.Generator, t: np.ndarray, sigma: np.ndarray, tau_s: float
) -> np.ndarray:
    """A first-order Gauss-Markov error (N, k): stationary std ``sigma``, correlation ``tau_s``."""
    n, k = len(t), len(sigma)
    e = np.zeros((n, k))
    if n == 0:
        return e
    e[0] = rng.standard_normal(k) * sigma
    for i in range(1, n):
        a = np.exp(-max(t[i] - t[i - 1], 0.0) / tau_s)
        e[i] = a * e[i - 1] + np.sqrt(1.0 - a * a) * sigma * rng.standard_normal(k)
    return e


def _numsats(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Satellites tracked: a slow random walk in 7..11 (changes every few seconds)."""
    out = np.zeros(len(t), dtype=np.int64)
    n = int(rng.integers(9, 12))
    next_change = (t[0] if len(t) else 0.0) + rng.uniform(2.0, 6.0)
    for i, ti in enumerate(t):
        if ti >= next_change:
            n = int(np.clip(n + rng.choice([-1, 1]), 7, 11))
            next_change = ti + rng.uniform(2.0, 6.0)
        out[i] = n
    return out


def _gps_mode(noise_m: float) -> int:
    """OXTS position mode for a GPS error level: 6 RTK integer, 5 RTK float, 4 DGPS, 3 SPS."""
    if noise_m < 0.05:
        return 6
    if noise_m < 0.5:
        return 5
    if noise_m < 2.0:
        return 4
    return 3


def drive_to_oxts(
    drive: Any,
    frame: LocalFrame,
    rng: np.random.Generator,
    gps_noise_m: float = 0.0,
    imu_noise: ImuNoise = NO_IMU_NOISE,
    gps_tau_s: float = 20.0,
) -> np.ndarray:
    """The (N, 30) float64 OXTS packets of a drive at its frame times ``drive.timestamps_s``.

    ``drive`` provides ``timestamps_s`` (N,), ``T_imu2enu`` (N, 4, 4) in ``frame``,
    ``velocity_at(t)`` and ``acceleration_at(t)`` (world, (M, 3)) and ``angular_rate_at(t)``
    (body, (M, 3)). ``gps_noise_m`` is the 1-sigma horizontal GPS error per axis (east, north;
    1.5x vertically), a Gauss-Markov process with correlation time ``gps_tau_s``; 0 gives the
    true position (RTK-like, what KITTI treats as ground truth). Orientation is always exact.
    """
    t = np.asarray(drive.timestamps_s, dtype=np.float64)
    T = np.asarray(drive.T_imu2enu, dtype=np.float64).reshape(len(t), 4, 4).copy()
    n = len(t)
    out = np.zeros((n, len(OXTS_FIELDS)), dtype=np.float64)
    if n == 0:
        return out
    if gps_noise_m > 0:
        sig = np.array([gps_noise_m, gps_noise_m, 1.5 * gps_noise_m])
        T[:, :3, 3] += _gauss_markov(rng, t, sig, gps_tau_s)
    lat, lon, alt, roll, pitch, yaw = poses_to_oxts_latlon(T, frame)
    out[:, 0], out[:, 1], out[:, 2] = lat, lon, alt
    out[:, 3], out[:, 4], out[:, 5] = roll, pitch, yaw

    R_body = np.asarray(drive.T_imu2enu, dtype=np.float64).reshape(n, 4, 4)[:, :3, :3]
    R_head = _heading_rot(np.asarray(yaw))
    v = np.asarray(drive.velocity_at(t), dtype=np.float64).reshape(n, 3)
    a = np.asarray(drive.acceleration_at(t), dtype=np.float64).reshape(n, 3)
    w_body = np.asarray(drive.angular_rate_at(t), dtype=np.float64).reshape(n, 3)
    v = v + imu_noise.vel_mps * rng.standard_normal(v.shape)
    f_world = a + np.array([0.0, 0.0, GRAVITY_MPS2])
    f_body = np.einsum("nji,nj->ni", R_body, f_world)  # R^T f
    f_body = f_body + imu_noise.accel_mps2 * rng.standard_normal(f_body.shape)
    w_body = w_body + imu_noise.gyro_rps * rng.standard_normal(w_body.shape)
    # heading-frame quantities from the (noisy) body / world ones, so the fields stay coherent
    f_head = np.einsum("nji,njk,nk->ni", R_head, R_body, f_body)
    w_head = np.einsum("nji,njk,nk->ni", R_head, R_body, w_body)
    v_head = np.einsum("nji,nj->ni", R_head, v)

    out[:, _IDX["vn"]], out[:, _IDX["ve"]] = v[:, 1], v[:, 0]
    out[:, _IDX["vf"] : _IDX["vu"] + 1] = v_head
    out[:, _IDX["ax"] : _IDX["ax"] + 3] = f_body
    out[:, _IDX["af"] : _IDX["au"] + 1] = f_head
    out[:, _IDX["wx"] : _IDX["wz"] + 1] = w_body
    out[:, _IDX["wf"] : _IDX["wu"] + 1] = w_head

    sats = _numsats(rng, t)
    degrade = 1.0 + 0.06 * (11 - sats)
    sigma_h = max(gps_noise_m, 0.019)  # m per axis; the real logs read ~0.027 m = sqrt(2) 0.019
    out[:, _IDX["pos_accuracy"]] = np.sqrt(2.0) * sigma_h * degrade
    out[:, _IDX["vel_accuracy"]] = np.sqrt(2.0) * max(imu_noise.vel_mps, 0.0085) * degrade
    mode = _gps_mode(gps_noise_m)
    out[:, _IDX["navstat"]] = 4
    out[:, _IDX["numsats"]] = sats
    out[:, _IDX["posmode"]] = mode
    out[:, _IDX["velmode"]] = mode
    out[:, _IDX["orimode"]] = mode
    return out


def _fmt(v: float) -> str:
    s = f"{float(v) + 0.0:.14g}"  # + 0.0 turns -0.0 into 0.0
    return "0" if s == "-0" else s


def format_oxts_line(packet: Sequence[float] | np.ndarray) -> str:
    """One packet as the text of a KITTI ``oxts/data/<frame>.txt`` file (with the newline)."""
    p = np.asarray(packet, dtype=np.float64).ravel()
    if p.shape != (len(OXTS_FIELDS),):
        raise ValueError(f"an OXTS packet has {len(OXTS_FIELDS)} fields, got {p.size}")
    parts = [str(int(round(v))) if i in _INT_FIELDS else _fmt(v) for i, v in enumerate(p.tolist())]
    return " ".join(parts) + "\n"


def write_oxts_dir(oxts_dir: str | Path, packets: np.ndarray, timestamps: Sequence[str]) -> None:
    """Write ``oxts/{data/<10-digit>.txt, timestamps.txt, dataformat.txt}`` atomically."""
    oxts_dir = Path(oxts_dir)
    packets = np.asarray(packets, dtype=np.float64)
    if len(packets) != len(timestamps):
        raise ValueError(f"{len(packets)} packets but {len(timestamps)} timestamps")
    for i, p in enumerate(packets):
        atomic_write_text(oxts_dir / "data" / f"{i:010d}.txt", format_oxts_line(p))
    atomic_write_text(oxts_dir / "timestamps.txt", "".join(f"{s}\n" for s in timestamps))
    atomic_write_text(oxts_dir / "dataformat.txt", KITTI_OXTS_DATAFORMAT)

"""Conventions of the Ford Multi-AV Seasonal files that the Ford fixture writes: a Ford-like
local frame and front-left camera, rotation quaternions, POSIX log dates, SIBCL's satellite
image names, and the bytes of NPY and binary PCD files. The layout itself is documented in
:mod:`sibcl_fg.synth.ford_layout`.
"""

from __future__ import annotations

import datetime as _dt
import io
import math

import numpy as np

from sibcl_fg.geometry.geodesy import LocalFrame

FORD_ORIGIN = (42.30, -83.23, 180.0)
"""A Ford-like local frame origin (lat deg, lon deg, alt m): Dearborn, Michigan."""
FORD_K = np.array([[950.0, 0.0, 827.5], [0.0, 950.0, 429.5], [0.0, 0.0, 1.0]])
"""Ford-like front-left intrinsics at 1656 x 860 (~82 deg horizontal field of view); made up for
the fixture, not Ford's calibration."""
SAT_ZOOM = 18
SAT_SCALE = 2
SAT_SIZE_PX = 1280  # 640 x 640 at scale 2
LIDAR_ABOVE_IMU_M = 0.8  # m, the survey scanner above the IMU (1.73 m above the road)
_DAY_START_S = 10 * 3600


def _rot_z(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    """Rotation by ``a`` rad about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# Camera optical frame (x right, y down, z forward) -> FRD body axes (x fwd, y right, z down).
_R_OPTICAL2FRD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# FRD body -> FLU body (the synthetic IMU / OXTS axes): a 180 deg rotation about x.
T_FRD2FLU = np.diag([1.0, -1.0, -1.0, 1.0])


def default_cam2body() -> np.ndarray:
    """A Ford-like ``T_cam2body`` (4x4): the front-left camera 1.0 m ahead of the body origin,
    0.4 m left, 0.7 m up (1.63 m above the road), yawed 1.5 deg left and pitched 2 deg down."""
    R = _rot_z(math.radians(-1.5)) @ _rot_y(math.radians(-2.0)) @ _R_OPTICAL2FRD
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [1.0, -0.4, -0.7]
    return T


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = float(np.trace(R))
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (R[j, i] + R[i, j]) / s
        v[k] = (R[k, i] + R[i, k]) / s
        q = ((R[k, j] - R[j, k]) / s, v[0], v[1], v[2])
    q = np.asarray(q) / np.linalg.norm(q)
    q = -q if q[0] < 0 else q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


def ford_frame(alt0: float = FORD_ORIGIN[2]) -> LocalFrame:
    """The synthetic world's local frame at the Ford-like origin (42.30 N, 83.23 W)."""
    return LocalFrame(FORD_ORIGIN[0], FORD_ORIGIN[1], alt0)


def log_date_posix(log_id: str) -> float:
    """POSIX seconds of ``<log date> 10:00:00 UTC`` for a log id ``YYYY-MM-DD-V2-LogN``."""
    try:
        day = _dt.datetime.strptime(log_id[:10], "%Y-%m-%d").replace(tzinfo=_dt.timezone.utc)
    except ValueError as err:
        raise ValueError(f"log id {log_id!r}: expected 'YYYY-MM-DD-V2-LogN'") from err
    return day.timestamp() + _DAY_START_S


def satellite_image_name(k: int, lat: float, lon: float) -> str:
    """SIBCL's satellite file name (``downloading_satellite_images.py``)."""
    return (
        f"satellite_{k}_lat_{float(lat)!r}_long_{float(lon)!r}_zoom_{SAT_ZOOM}"
        f"_size_{SAT_SIZE_PX // SAT_SCALE}x{SAT_SIZE_PX // SAT_SCALE}_scale_{SAT_SCALE}.png"
    )


def npy_bytes(a: np.ndarray) -> bytes:
    """The bytes of an ``.npy`` file of ``a`` (no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def pcd_bytes(xyz: np.ndarray, label: np.ndarray | None = None) -> bytes:
    """A binary PCD v0.7 file of float32 ``x y z`` (and uint32 ``label``) points."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    n = len(xyz)
    names, dtypes = ["x", "y", "z"], [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if label is not None:
        names.append("label")
        dtypes.append(("label", "<u4"))
    rec = np.zeros(n, dtype=np.dtype(dtypes))
    rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if label is not None:
        rec["label"] = np.asarray(label).reshape(-1)
    k = len(names)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(names)}\n"
        f"SIZE {' '.join(['4'] * k)}\n"
        f"TYPE {' '.join(['F', 'F', 'F', 'U'][:k])}\n"
        f"COUNT {' '.join(['1'] * k)}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return header.encode("ascii") + rec.tobytes()

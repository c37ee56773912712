"""FordAV-CVL layout: its names and paths, the front-left camera calibration and the
``info_files`` (image names, GPS, attitude, satellite pairing) of a log.

The layout and the conventions are described in :mod:`sibcl_fg.data.ford`, which reads the
dataset with these functions (and re-exports them). Every missing or malformed file raises
:class:`DataError` naming the file and what was expected.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sibcl_fg.data.oxts import DataError

FORD_LOGS: dict[str, str] = {
    "train": "2017-08-04-V2-Log4",
    "val": "2017-07-24-V2-Log4",
    "test": "2017-10-26-V2-Log4",
}
"""SIBCL's FordAV-CVL log of each split."""
FORD_IMAGE_SIZE = (1656, 860)
"""px, (width, height) of Ford's front-left camera (SIBCL's ``query_ori_size`` = (860, 1656))."""
CALIB_DIR = "V2"
INTRINSICS_FILE = "cameraFrontLeftIntrinsics.yaml"
EXTRINSICS_FILE = "cameraFrontLeft_body.yaml"
INFO_DIR = "info_files"
POINTS_DIR = "pcd"
SAT_DIR = "Satellite_Images_18"
INFO_ARRAYS = {
    "gps": "groundview_gps.npy",
    "yaw": "groundview_yaws_pose_gt.npy",
    "pitch": "groundview_pitchs_pose_gt.npy",
    "roll": "groundview_rolls_pose_gt.npy",
    "pair": "groundview_satellite_pair.npy",
}
T_FRD2FLU = np.diag([1.0, -1.0, -1.0, 1.0])
"""Ford body (x forward, y right, z down) -> OXTS-style IMU axes (x forward, y left, z up)."""
_NAME_RE = re.compile(r"^(?P<stamp>\d+)\.(?:png|jpg|jpeg)$", re.IGNORECASE)


# --------------------------------------------------------------------------- calibration
def _read_yaml(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise DataError(f"{path}: {what} not found (expected Ford's {CALIB_DIR} calibration)")
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise DataError(f"{path}: not valid YAML ({err})") from err
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected a YAML mapping ({what})")
    return doc


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of a (Hamilton) quaternion ``w + xi + yj + zk``, normalised first."""
    q = np.array([w, x, y, z], np.float64)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


@dataclass
class FordCalib:
    """Front-left camera intrinsics and its pose on the body."""

    K: np.ndarray  # (3, 3) for images of `image_size`
    image_size: tuple[int, int]  # (w, h) px the K is for
    T_cam2body: np.ndarray  # (4, 4), camera optical -> body (FRD)

    @property
    def T_cam2imu(self) -> np.ndarray:
        """Camera -> OXTS-style IMU axes (x forward, y left, z up) at the body origin."""
        return T_FRD2FLU @ self.T_cam2body

    def K_for(self, width: int, height: int) -> np.ndarray:
        """K scaled to an image of ``width`` x ``height`` px (pixel-centre convention)."""
        sx, sy = width / self.image_size[0], height / self.image_size[1]
        K = self.K.copy()
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return K


def read_ford_calib(calib_dir: str | Path) -> FordCalib:
    """Read ``cameraFrontLeftIntrinsics.yaml`` and ``cameraFrontLeft_body.yaml``."""
    calib_dir = Path(calib_dir)
    p_in = calib_dir / INTRINSICS_FILE
    doc = _read_yaml(p_in, "front-left camera intrinsics")
    try:
        K = np.asarray(doc["K"], np.float64)
        if K.size != 9 or not np.all(np.isfinite(K)):
            raise ValueError
        K = K.reshape(3, 3)
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(f"{p_in}: expected 'K: [9 numbers]' (row-major 3x3), got "
                        f"{doc.get('K')!r}") from err  # fmt: skip
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-6:
        raise DataError(f"{p_in}: K is not a pinhole intrinsic matrix: {K.tolist()}")
    size = FORD_IMAGE_SIZE
    if "width" in doc or "height" in doc:
        try:
            size = (int(doc["width"]), int(doc["height"]))
            if size[0] <= 0 or size[1] <= 0:
                raise ValueError
        except (KeyError, TypeError, ValueError) as err:
            raise DataError(f"{p_in}: expected positive integer 'width' and 'height'") from err
    p_ex = calib_dir / EXTRINSICS_FILE
    doc = _read_yaml(p_ex, "front-left camera to body transform")
    try:
        tr = doc["transform"]
        t = np.array([float(tr["translation"][k]) for k in "xyz"])
        q = [float(tr["rotation"][k]) for k in "wxyz"]
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(f"{p_ex}: expected transform.translation {{x, y, z}} and "
                        "transform.rotation {x, y, z, w}") from err  # fmt: skip
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or abs(np.linalg.norm(q) - 1) > 1e-3:
        raise DataError(f"{p_ex}: expected a finite translation and a unit quaternion, got "
                        f"t={t.tolist()}, q(w,x,y,z)={q}")  # fmt: skip
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(*q)
    T[:3, 3] = t
    return FordCalib(K=K, image_size=size, T_cam2body=T)


# --------------------------------------------------------------------------- info files
def read_names(path: str | Path) -> list[str]:
    """Image names of ``<log>-FL-names.txt``: the header line (SIBCL drops the first line)
    skipped, then one ``<stamp>.png`` a line."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: image name list not found (expected info_files/<log>-FL-"
                        "names.txt)")  # fmt: skip
    lines = path.read_text().splitlines()
    start = 0
    if lines and not _NAME_RE.match(lines[0].strip()):
        start = 1  # the header line
    names = []
    for i in range(start, len(lines)):
        s = lines[i].strip()
        if not s:
            continue
        if not _NAME_RE.match(s):
            raise DataError(f"{path}:{i + 1}: expected an image name '<timestamp_us>.png', got "
                            f"{lines[i]!r}")  # fmt: skip
        names.append(s)
    if not names:
        raise DataError(f"{path}: no image names (expected a header line, then <stamp>.png lines)")
    return names


def name_timestamp(name: str) -> float:
    """POSIX seconds of an image name ``<microseconds since the epoch>.png`` (one that
    :func:`read_names` accepted)."""
    m = _NAME_RE.match(name)
    assert m is not None  # checked by read_names
    return int(m["stamp"]) * 1e-6


def read_info_array(path: str | Path, n: int, cols: int | None, what: str) -> np.ndarray:
    """A ``.npy`` of ``info_files``: ``(n,)`` (``cols`` None) or ``(n, >= cols)``, finite."""
    path = Path(path)
    shape = f"({n},)" if cols is None else f"({n}, >= {cols})"
    if not path.is_file():
        raise DataError(f"{path}: {what} not found (expected a {shape} .npy array)")
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: not a readable .npy array ({err}); expected {shape} {what}") \
            from err  # fmt: skip
    a = np.asarray(a)
    if cols is None and a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    ok_shape = a.shape == (n,) if cols is None else (a.ndim == 2 and a.shape[0] == n
                                                     and a.shape[1] >= cols)  # fmt: skip
    if not ok_shape:
        raise DataError(f"{path}: {what} has shape {a.shape}, expected {shape} (one row per "
                        "image name)")  # fmt: skip
    if not np.issubdtype(a.dtype, np.number):
        raise DataError(f"{path}: {what} has dtype {a.dtype}, expected numbers")
    a = a.astype(np.float64)
    bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(n, -1)), axis=1))
    if len(bad):
        raise DataError(f"{path}: row {int(bad[0])} of {what} is not finite: {a[bad[0]]}")
    return a


def ned_to_oxts(roll_deg: Any, pitch_deg: Any, heading_deg: Any) -> tuple[Any, Any, Any]:
    """Ford NED attitude (deg) -> OXTS (roll, pitch, yaw) in rad (see the module docstring)."""
    roll = np.radians(roll_deg)
    pitch = -np.radians(pitch_deg)
    yaw = np.radians(90.0 - np.asarray(heading_deg, np.float64))
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return roll, pitch, yaw


__all__ = [
    "CALIB_DIR",
    "EXTRINSICS_FILE",
    "FORD_IMAGE_SIZE",
    "FORD_LOGS",
    "INFO_ARRAYS",
    "INFO_DIR",
    "INTRINSICS_FILE",
    "POINTS_DIR",
    "SAT_DIR",
    "T_FRD2FLU",
    "FordCalib",
    "name_timestamp",
    "ned_to_oxts",
    "quaternion_to_matrix",
    "read_ford_calib",
    "read_info_array",
    "read_names",
]

"""KITTI raw calibration: parse and write `calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt`.

The chain (CONVENTIONS.md): `T_velo2cam2 = T(t_cam0_to_cam2) @ R_rect_00 @ [R | T]_velo2cam0`,
`K = P_rect_02[:, :3]`, `t_cam0_to_cam2 = K^-1 P_rect_02[:, 3]`, `p_velo = R p_imu + T`.
The defaults are the real KITTI raw calibration of day 2011_09_26 (files
`kitti_raw/2011_09_26/calib_*.txt` of the project's shared data), so the synthetic world
mounts its sensors exactly as on the KITTI car.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sibcl_fg.data.oxts import DataError
from sibcl_fg.io import atomic_write_text

# Source: KITTI raw 2011_09_26, calib_cam_to_cam.txt (P_rect_02, R_rect_00, S_rect_02).
P_RECT_02_2011_09_26 = np.array(
    [
        [7.215377e02, 0.0, 6.095593e02, 4.485728e01],
        [0.0, 7.215377e02, 1.728540e02, 2.163791e-01],
        [0.0, 0.0, 1.0, 2.745884e-03],
    ]
)
R_RECT_00_2011_09_26 = np.array(
    [
        [9.999239e-01, 9.837760e-03, -7.445048e-03],
        [-9.869795e-03, 9.999421e-01, -4.278459e-03],
        [7.402527e-03, 4.351614e-03, 9.999631e-01],
    ]
)
IMAGE_SIZE_2011_09_26 = (1242, 375)  # px, (width, height) of the rectified image_02
# Source: KITTI raw 2011_09_26, calib_velo_to_cam.txt.
R_VELO2CAM0_2011_09_26 = np.array(
    [
        [7.533745e-03, -9.999714e-01, -6.166020e-04],
        [1.480249e-02, 7.280733e-04, -9.998902e-01],
        [9.998621e-01, 7.523790e-03, 1.480755e-02],
    ]
)
T_VELO2CAM0_2011_09_26 = np.array([-4.069766e-03, -7.631618e-02, -2.717806e-01])  # m
# Source: KITTI raw 2011_09_26, calib_imu_to_velo.txt.
R_IMU2VELO_2011_09_26 = np.array(
    [
        [9.999976e-01, 7.553071e-04, -2.035826e-03],
        [-7.854027e-04, 9.998898e-01, -1.482298e-02],
        [2.024406e-03, 1.482454e-02, 9.998881e-01],
    ]
)
T_IMU2VELO_2011_09_26 = np.array([-8.086759e-01, 3.195559e-01, -7.997231e-01])  # m
# KITTI sensor setup: the IMU sits 0.93 m above the road (velodyne 1.73 m, cameras 1.65 m).
IMU_HEIGHT_M = 0.93


def _rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


@dataclass
class KittiCalib:
    """The image_02 camera and the velodyne/IMU extrinsics of one KITTI recording day."""

    P_rect_02: np.ndarray = field(default_factory=lambda: P_RECT_02_2011_09_26.copy())
    R_rect_00: np.ndarray = field(default_factory=lambda: R_RECT_00_2011_09_26.copy())
    image_size: tuple[int, int] = IMAGE_SIZE_2011_09_26  # px (width, height)
    R_velo2cam0: np.ndarray = field(default_factory=lambda: R_VELO2CAM0_2011_09_26.copy())
    t_velo2cam0: np.ndarray = field(default_factory=lambda: T_VELO2CAM0_2011_09_26.copy())
    R_imu2velo: np.ndarray = field(default_factory=lambda: R_IMU2VELO_2011_09_26.copy())
    t_imu2velo: np.ndarray = field(default_factory=lambda: T_IMU2VELO_2011_09_26.copy())

    @property
    def K(self) -> np.ndarray:
        return self.P_rect_02[:, :3].copy()

    @property
    def t_cam0_to_cam2(self) -> np.ndarray:
        return np.linalg.solve(self.K, self.P_rect_02[:, 3])

    @property
    def T_velo2cam2(self) -> np.ndarray:
        T_rect = _rt(self.R_rect_00, np.zeros(3))
        T_shift = _rt(np.eye(3), self.t_cam0_to_cam2)
        return T_shift @ T_rect @ _rt(self.R_velo2cam0, self.t_velo2cam0)

    @property
    def T_imu2velo(self) -> np.ndarray:
        return _rt(self.R_imu2velo, self.t_imu2velo)

    @property
    def T_imu2cam2(self) -> np.ndarray:
        return self.T_velo2cam2 @ self.T_imu2velo

    @property
    def T_cam2imu(self) -> np.ndarray:
        return np.linalg.inv(self.T_imu2cam2)

    @property
    def T_velo2imu(self) -> np.ndarray:
        return np.linalg.inv(self.T_imu2velo)


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.6e}" for v in np.asarray(values, dtype=np.float64).ravel())


def read_calib_file(path: str | Path) -> dict[str, np.ndarray]:
    """`key: numbers` lines of a KITTI calibration file; non-numeric values are skipped."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    out: dict[str, np.ndarray] = {}
    for i, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataError(f"{path}:{i + 1}: expected 'key: values', got {line!r}")
        try:
            out[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
    return out


def _get(values: dict[str, np.ndarray], key: str, n: int, path: Path) -> np.ndarray:
    if key not in values:
        raise DataError(f"{path}: missing key '{key}'")
    if values[key].size != n:
        raise DataError(f"{path}: key '{key}' must have {n} numbers, got {values[key].size}")
    return values[key]


def read_kitti_calib(date_dir: str | Path) -> KittiCalib:
    """Parse the three calibration files of `raw_data/<date>/`."""
    date_dir = Path(date_dir)
    c2c_path = date_dir / "calib_cam_to_cam.txt"
    v2c_path = date_dir / "calib_velo_to_cam.txt"
    i2v_path = date_dir / "calib_imu_to_velo.txt"
    c2c = read_calib_file(c2c_path)
    v2c = read_calib_file(v2c_path)
    i2v = read_calib_file(i2v_path)
    size = _get(c2c, "S_rect_02", 2, c2c_path)
    return KittiCalib(
        P_rect_02=_get(c2c, "P_rect_02", 12, c2c_path).reshape(3, 4),
        R_rect_00=_get(c2c, "R_rect_00", 9, c2c_path).reshape(3, 3),
        image_size=(int(round(size[0])), int(round(size[1]))),
        R_velo2cam0=_get(v2c, "R", 9, v2c_path).reshape(3, 3),
        t_velo2cam0=_get(v2c, "T", 3, v2c_path),
        R_imu2velo=_get(i2v, "R", 9, i2v_path).reshape(3, 3),
        t_imu2velo=_get(i2v, "T", 3, i2v_path),
    )


def write_kitti_calib(calib: KittiCalib, date_dir: str | Path) -> None:
    """Write the three calibration files in KITTI's text format (rectified cameras only)."""
    date_dir = Path(date_dir)
    w, h = calib.image_size
    K = calib.K
    cam_lines = [
        "calib_time: 01-Jan-2026 00:00:00",
        "corner_dist: 9.950000e-02",
        f"S_rect_00: {_fmt([w, h])}",
        f"R_rect_00: {_fmt(calib.R_rect_00)}",
        f"P_rect_00: {_fmt(np.hstack([K, np.zeros((3, 1))]))}",
        f"S_rect_02: {_fmt([w, h])}",
        f"R_rect_02: {_fmt(np.eye(3))}",
        f"P_rect_02: {_fmt(calib.P_rect_02)}",
    ]
    atomic_write_text(date_dir / "calib_cam_to_cam.txt", "\n".join(cam_lines) + "\n")
    velo_lines = [
        "calib_time: 01-Jan-2026 00:00:00",
        f"R: {_fmt(calib.R_velo2cam0)}",
        f"T: {_fmt(calib.t_velo2cam0)}",
        "delta_f: 0.000000e+00 0.000000e+00",
        "delta_c: 0.000000e+00 0.000000e+00",
    ]
    atomic_write_text(date_dir / "calib_velo_to_cam.txt", "\n".join(velo_lines) + "\n")
    imu_lines = [
        "calib_time: 01-Jan-2026 00:00:00",
        f"R: {_fmt(calib.R_imu2velo)}",
        f"T: {_fmt(calib.t_imu2velo)}",
    ]
    atomic_write_text(date_dir / "calib_imu_to_velo.txt", "\n".join(imu_lines) + "\n")

"""KISS-ICP LiDAR odometry over raw (motion-distorted) velodyne scans.

The only module of the project that imports kiss_icp. Scans are deskewed by KISS-ICP with the
per-point KITTI timestamps (fraction of the 10 Hz sweep, 0.5 * (-atan2(y, x) / pi + 1)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class KissConfig:
    """KISS-ICP settings (see kiss_icp.config)."""

    max_range_m: float = 100.0  # m, points farther away are dropped
    min_range_m: float = 2.5  # m, points closer are dropped (ego vehicle)
    voxel_size_m: float | None = None  # m, default max_range / 100 (KISS-ICP's rule)
    deskew: bool = True
    max_points_per_voxel: int = 20
    max_threads: int = 0  # 0 = all cores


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

    def register(self, points_xyz: np.ndarray, time_frac: np.ndarray | None = None) -> np.ndarray:
        """Register one scan (N, 3) in the velodyne frame; return its pose T_velo2odom (4, 4)."""
        pts = np.ascontiguousarray(points_xyz[:, :3], dtype=np.float64)
        if time_frac is None:
            time_frac = kitti_time_frac(pts)
        self._icp.register_frame(pts, np.ascontiguousarray(time_frac, dtype=np.float64))
        return self._icp.last_pose.copy()

"""KISS-ICP wrapper: planar steps of the vehicle from scan poses (KISS-ICP itself runs in the
pipeline tests and scripts/bench_kiss_icp_synth.py)."""

from __future__ import annotations

import numpy as np
import pytest

from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.geometry.pose import euler_zyx_to_R
from sibcl_fg.odometry.kiss import planar_deltas


def _T(roll: float, pitch: float, yaw: float, t: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(euler_zyx_to_R(roll, pitch, yaw), np.float64)
    T[:3, 3] = t
    return T


def test_planar_deltas_match_map_pose_between() -> None:
    rng = np.random.default_rng(0)
    n = 20
    yaw = np.cumsum(rng.uniform(-0.1, 0.1, n))
    xy = np.cumsum(rng.uniform(0.5, 1.5, (n, 2)), axis=0)
    rp = rng.uniform(-0.05, 0.05, (n, 2))
    z = rng.uniform(-0.3, 0.3, n)
    T_imu2w = np.stack(
        [_T(rp[k, 0], rp[k, 1], yaw[k], (xy[k, 0], xy[k, 1], z[k])) for k in range(n)]
    )
    T_velo2imu = _T(0.01, -0.02, 0.03, (0.8, -0.3, 0.9))
    # an odometry frame that is not the world: the first scan's pose, as KISS-ICP reports it
    T_velo2w = T_imu2w @ T_velo2imu
    T_velo2odom = np.linalg.inv(T_velo2w[0]) @ T_velo2w
    d = planar_deltas(T_velo2odom, T_velo2imu, rp)
    poses = MapPose(np.concatenate([xy, yaw[:, None]], 1))
    want = poses[:-1].between(poses[1:]).numpy()
    np.testing.assert_allclose(d, want, atol=1e-9)
    # ignoring the tilt is wrong by the tilt (the check can fail)
    d_level = planar_deltas(T_velo2odom, T_velo2imu, None)
    assert np.abs(d_level[:, :2] - want[:, :2]).max() > 1e-3


def test_planar_deltas_bad_shapes() -> None:
    with pytest.raises(ValueError, match="T_velo2odom"):
        planar_deltas(np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="roll_pitch"):
        planar_deltas(np.stack([np.eye(4)] * 3), np.eye(4), np.zeros((2, 2)))
    assert planar_deltas(np.eye(4)[None], np.eye(4)).shape == (0, 3)

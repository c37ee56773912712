"""KISS-ICP wrapper: planar steps of the vehicle from scan poses (KISS-ICP itself runs in the
pipeline tests and scripts/bench_kiss_icp_synth.py)."""

from __future__ import annotations

import math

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


def test_oxts_motion_velo_moves_the_velodyne_as_the_imu_moves() -> None:
    """The seed of the constant-velocity model: an IMU moving at vf = 10 m/s while turning at
    0.5 rad/s moves a velodyne mounted 1 m ahead of it, rotated 90 deg about z, by the
    conjugated motion; the rotation is orthonormal even from a calibration that is not."""
    from sibcl_fg.odometry.kiss import OXTS_VF, OXTS_WU, oxts_motion_velo

    oxts = np.zeros(30)
    oxts[OXTS_VF], oxts[OXTS_WU] = 10.0, 0.5
    T_velo2imu = np.eye(4)
    T_velo2imu[:3, :3] = euler_zyx_to_R(0.0, 0.0, np.pi / 2)
    T_velo2imu[0, 3] = 1.0
    D = oxts_motion_velo(oxts, T_velo2imu, dt_s=0.1)
    # the same motion composed by hand: IMU pose after 0.1 s, then back into the velodyne
    D_imu = np.eye(4)
    D_imu[:3, :3] = euler_zyx_to_R(0.0, 0.0, 0.05)
    D_imu[0, 3] = 1.0
    want = np.linalg.inv(T_velo2imu) @ D_imu @ T_velo2imu
    np.testing.assert_allclose(D, want, atol=1e-12)
    assert np.linalg.norm(D[:3, 3]) == pytest.approx(np.linalg.norm(want[:3, 3]))
    sloppy = T_velo2imu.copy()
    sloppy[:3, :3] += 1e-6  # printed digits of a calibration file
    R = oxts_motion_velo(oxts, sloppy)[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def _box_walls(rng: np.random.Generator, n: int, x_m: tuple[float, float],
               y_m: tuple[float, float], half_m: float) -> np.ndarray:  # fmt: skip
    """(n, 3) points on the four walls x = x_m, y = y_m of a box room (heights drawn in
    +-half_m; the caller may redraw them)."""
    wall = rng.uniform(-half_m, half_m, (n, 3))
    side = rng.integers(0, 4, n)
    wall[side == 0, 0], wall[side == 1, 0] = x_m[1], x_m[0]
    wall[side == 2, 1], wall[side == 3, 1] = y_m[1], y_m[0]
    return wall


def test_seed_motion_starts_the_model_and_min_z_drops_low_points() -> None:
    from sibcl_fg.config import ConfigError
    from sibcl_fg.odometry.kiss import KissConfig, KissOdometry

    rng = np.random.default_rng(0)
    # a box room 20 x 20 x 4 m around the sensor: walls and a floor 1.7 m below it
    n = 4000
    wall = _box_walls(rng, n, (-10.0, 10.0), (-10.0, 10.0), 10.0)
    wall[:, 2] = rng.uniform(-1.7, 2.3, n)
    floor = np.c_[rng.uniform(-10, 10, (n, 2)), np.full(n, -1.7)]
    scan = np.r_[wall, floor]
    odo = KissOdometry(KissConfig(max_threads=1, min_z_m=-1.0, deskew=False))
    seed = np.eye(4)
    seed[0, 3] = 0.5
    odo.seed_motion(seed)
    T0 = odo.register(scan, np.zeros(len(scan)))
    # the first scan's sweep ends at the seeded prediction (nothing to align to yet); the frame's
    # pose (mid-sweep, pose_time_frac 0.5) is half the seeded motion before that
    assert T0[0, 3] == pytest.approx(0.25, abs=1e-9)
    with pytest.raises(RuntimeError, match="registered already"):
        odo.seed_motion(seed)
    with pytest.raises(ValueError, match="finite"):
        KissOdometry(KissConfig(max_threads=1)).seed_motion(np.full((4, 4), np.nan))
    with pytest.raises(ConfigError, match="min_z_m"):
        KissConfig(min_z_m=float("inf"))
    from sibcl_fg.odometry.kiss import drop_low_points

    t = np.linspace(0, 1, len(scan))
    kept, t_kept = drop_low_points(scan, t, -1.0)
    assert len(kept) == len(t_kept) and kept[:, 2].min() >= -1.0
    assert not np.any(kept[:, 2] == -1.7) and len(kept) > 0.5 * n  # the floor is gone
    np.testing.assert_array_equal(t_kept, t[scan[:, 2] >= -1.0])
    assert drop_low_points(scan, t, None)[0] is scan


def _twist_series_exp(xi: np.ndarray) -> np.ndarray:
    """exp of the 4 x 4 twist matrix by its power series (the reference of se3_exp)."""
    M = np.zeros((4, 4))
    v, w = xi[:3], xi[3:]
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    E, P = np.eye(4), np.eye(4)
    for k in range(1, 40):
        P = P @ M / k
        E = E + P
    return E


@pytest.mark.parametrize("scale", [0.0, 1e-7, 1e-3, 0.3, 2.0])
def test_se3_exp_log_match_the_series_and_invert(scale: float) -> None:
    from sibcl_fg.odometry.kiss import se3_exp, se3_log

    xi = np.random.default_rng(3).normal(size=6) * scale
    T = se3_exp(xi)
    np.testing.assert_allclose(T, _twist_series_exp(xi), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)


def test_pose_along_motion_walks_the_constant_velocity_screw() -> None:
    from sibcl_fg.odometry.kiss import pose_along_motion, se3_exp

    rng = np.random.default_rng(4)
    T_end, D = se3_exp(rng.normal(size=6)), se3_exp(rng.normal(size=6) * 0.3)
    np.testing.assert_allclose(pose_along_motion(T_end, D, 0.0), T_end, atol=1e-12)
    np.testing.assert_allclose(pose_along_motion(T_end, D, -1.0), T_end @ np.linalg.inv(D),
                               atol=1e-12)  # fmt: skip
    half = pose_along_motion(T_end, D, -0.5)
    np.testing.assert_allclose(pose_along_motion(half, D, -0.5), T_end @ np.linalg.inv(D),
                               atol=1e-12)  # fmt: skip


def test_register_returns_the_pose_at_the_frames_time_in_the_sweep() -> None:
    """KISS-ICP's pose is the sweep's end: the frame's (pose_time_frac) is that pose moved back
    along the motion KISS-ICP estimated for the sweep (1.0: KISS-ICP's own); every step, the
    first one of an unseeded start too, is the motion between the frames' times."""
    from sibcl_fg.config import ConfigError
    from sibcl_fg.odometry.kiss import KissConfig, KissOdometry, pose_along_motion

    rng = np.random.default_rng(5)
    n = 3000
    room = _box_walls(rng, n, (-9.0, 12.0), (-11.0, 7.0), 12.0)  # not symmetric: yaw observable
    odos = {f: KissOdometry(KissConfig(max_threads=1, deskew=False, pose_time_frac=f))
            for f in (0.5, 0.25, 1.0)}  # fmt: skip
    yaw = 0.05  # rad a frame: a steady turn
    poses: dict[float, list[np.ndarray]] = {f: [] for f in odos}
    for k in range(4):
        c, s = np.cos(-k * yaw), np.sin(-k * yaw)
        scan = room @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
        for f, o in odos.items():
            poses[f].append(o.register(scan, np.full(n, 0.5)))
    yaw_of = lambda T: math.atan2(T[1, 0], T[0, 0])  # noqa: E731
    end = poses[1.0][-1]
    assert yaw_of(end) == pytest.approx(3 * yaw, abs=2e-3)
    for f in (0.5, 0.25):
        P = poses[f]
        step0 = np.linalg.inv(P[0]) @ P[1]  # an unseeded start: still a whole frame's turn
        assert yaw_of(step0) == pytest.approx(yaw, abs=2e-3)
        for k in range(1, 3):  # later steps as KISS-ICP's (a steady turn)
            np.testing.assert_allclose(np.linalg.inv(P[k]) @ P[k + 1],
                                       np.linalg.inv(poses[1.0][k]) @ poses[1.0][k + 1],
                                       atol=2e-3)  # fmt: skip
        # the newest pose: the end moved back by (1 - f) of the sweep's motion, up to the
        # odometry frame's fixed turn about the first pose
        back = np.linalg.inv(end) @ pose_along_motion(end, odos[f]._icp.last_delta, f - 1.0)
        C = odos[f]._C
        np.testing.assert_allclose(np.linalg.inv(C) @ P[-1], end @ back, atol=1e-9)
    with pytest.raises(ConfigError, match="pose_time_frac"):
        KissConfig(pose_time_frac=1.5)

"""LiDAR simulator: agreement with the camera depth, motion distortion, timestamps, materials."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sibcl_fg.data.calib import KittiCalib
from sibcl_fg.synth.camera_sim import render_camera
from sibcl_fg.synth.lidar_sim import LidarConfig, beam_elevations_deg, simulate_scan
from sibcl_fg.synth.tiny import level_vehicle_pose
from sibcl_fg.synth.world import CLASSES

CAL = KittiCalib()


def straight_drive(town, x0, y0, speed):
    """pose_velo_at for a vehicle driving east at `speed` m/s, at (x0, y0) at t = 0."""

    def pose_velo_at(times):
        return np.stack(
            [
                level_vehicle_pose(town, x0 + speed * t, y0, 0.0) @ CAL.T_velo2imu
                for t in np.atleast_1d(times)
            ]
        )

    return pose_velo_at


def to_enu(points, T):
    """Velodyne points (N, 3) with one pose (4, 4) or one pose per point (N, 4, 4)."""
    p = np.asarray(points, np.float64)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]


def nn_dist(query, ref):
    q, r = torch.as_tensor(query), torch.as_tensor(ref)
    return torch.cat([torch.cdist(c, r).min(1).values for c in q.split(500)]).numpy()


@pytest.fixture(scope="module")
def static_scan(town, caster):
    pose = straight_drive(town, -40.0, -2.0, 0.0)
    return simulate_scan(caster, town, pose, 0.0, LidarConfig(), np.random.default_rng(1))


def test_config_and_beams():
    el = beam_elevations_deg(LidarConfig())
    assert len(el) == 64 and el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.9)
    assert (np.diff(el) < 0).all()
    assert -np.diff(el)[:31].mean() < 0.7 * -np.diff(el)[33:].mean()  # denser near the horizon


def test_scan_fields_and_time_fraction(static_scan):
    s = static_scan
    p = s.points
    assert p.dtype == np.float32 and p.shape[1] == 4 and len(p) > 50000
    r = np.linalg.norm(p[:, :3], axis=1)
    cfg = LidarConfig()
    assert r.min() >= cfg.min_range_m and r.max() <= cfg.max_range_m
    assert p[:, 3].min() >= 0 and p[:, 3].max() <= 1
    tf = 0.5 * (-np.arctan2(p[:, 1].astype(np.float64), p[:, 0]) / np.pi + 1)
    np.testing.assert_allclose(s.time_frac, tf, atol=1e-6)
    assert s.time_frac.min() >= 0 and s.time_frac.max() <= 1
    assert (np.diff(s.time_frac) >= -1e-6).all()  # ordered by capture time
    assert s.t_start == pytest.approx(-0.05) and s.t_end == pytest.approx(0.05)
    np.testing.assert_allclose(s.times, s.t_start + s.time_frac * 0.1)
    front = (p[:, 0] > 5) & (np.abs(p[:, 1]) < 0.05 * p[:, 0])
    assert np.abs(s.time_frac[front] - 0.5).max() < 0.02  # forward at mid-sweep
    back = (p[:, 0] < -5) & (np.abs(p[:, 1]) < 0.05 * -p[:, 0])
    assert (np.minimum(s.time_frac[back], 1 - s.time_frac[back]) < 0.02).all()
    assert s.ring.min() == 0 and s.ring.max() == 63
    # ground points lie about 1.73 m below the sensor
    near = r < 8
    assert np.median(p[near, 2]) == pytest.approx(-1.73, abs=0.1)


def test_lidar_agrees_with_the_camera_depth(town, caster, static_scan):
    T_imu = level_vehicle_pose(town, -40.0, -2.0, 0.0)
    _, depth = render_camera(
        caster, town, T_imu @ CAL.T_cam2imu, CAL.K, CAL.image_size, (0.4, -0.5, 0.77), 1.0, None
    )
    p_cam = to_enu(static_scan.points[:, :3], CAL.T_velo2cam2)  # velodyne -> cam2
    uv = p_cam @ CAL.K.T
    u = np.round(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.round(uv[:, 1] / uv[:, 2]).astype(int)
    w, h = CAL.image_size
    ok = (p_cam[:, 2] > 1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    assert ok.sum() > 5000
    err = np.abs(p_cam[ok, 2] - depth[v[ok], u[ok]])
    assert np.median(err) <= 0.1


def test_motion_distortion_and_deskew(town, caster):
    # at x = -15 the walls, trunks and the parked car behind the vehicle are seen early and
    # late in the sweep, when the vehicle is up to 0.5 m away from its mid-sweep pose
    speed, x0 = 10.0, -15.0
    static = simulate_scan(
        caster,
        town,
        straight_drive(town, x0, -2.0, 0.0),
        0.0,
        LidarConfig(),
        np.random.default_rng(1),
    )
    pose = straight_drive(town, x0, -2.0, speed)
    moving = simulate_scan(caster, town, pose, 0.0, LidarConfig(), np.random.default_rng(2))
    T_mid = pose(np.array([0.0]))[0]

    def above_ground(p):  # flat ground hides the distortion (rings move with the sensor)
        return p[:, 2] > town.terrain.height(p[:, 0], p[:, 1]) + 0.3

    ref = to_enu(static.points[:, :3], T_mid)
    ref = ref[above_ground(ref)]
    naive = to_enu(moving.points[:, :3], T_mid)  # ignores the motion
    deskewed = to_enu(moving.points[:, :3], pose(moving.times))  # each point at its own time
    sel = above_ground(deskewed) & (np.linalg.norm(moving.points[:, :2], axis=1) < 30)
    idx = np.random.default_rng(0).choice(np.flatnonzero(sel), 3000, replace=False)
    d_naive, d_deskew = nn_dist(naive[idx], ref), nn_dist(deskewed[idx], ref)
    assert np.mean(d_deskew) < 0.4 * np.mean(d_naive)
    assert np.median(d_deskew) < 0.05
    # the distortion is what 10 m/s over +-50 ms gives: up to 0.5 m at the start and end
    dx = deskewed[:, 0] - naive[:, 0]
    np.testing.assert_allclose(dx, speed * moving.times, atol=1e-3)
    assert np.abs(dx).max() > 0.45


def test_reflectance_by_material(town, caster, static_scan):
    T = straight_drive(town, -40.0, -2.0, 0.0)(np.array([0.0]))[0]
    enu = to_enu(static_scan.points[:, :3], T)
    cls = caster.ground_class_at(enu[:, 0], enu[:, 1])
    low = enu[:, 2] < town.terrain.height(enu[:, 0], enu[:, 1]) + 0.1
    refl = static_scan.points[:, 3]
    mark = low & np.isin(cls, [CLASSES["marking"], CLASSES["crosswalk"]])
    road = low & (cls == CLASSES["road"])
    assert mark.sum() > 50 and road.sum() > 1000
    assert np.median(refl[mark]) > 2 * np.median(refl[road])


def test_determinism_dropout_and_moving_cars(town, caster):
    pose = straight_drive(town, 2.0 - 30.0, -2.0, 5.0)
    cfg = LidarConfig()
    a = simulate_scan(caster, town, pose, 1.0, cfg, np.random.default_rng(7), town.moving_cars.at)
    b = simulate_scan(caster, town, pose, 1.0, cfg, np.random.default_rng(7), town.moving_cars.at)
    assert a.points.tobytes() == b.points.tobytes() and a.ring.tobytes() == b.ring.tobytes()
    c = simulate_scan(caster, town, pose, 1.0, cfg, np.random.default_rng(8), town.moving_cars.at)
    assert c.points.tobytes() != a.points.tobytes()
    # base dropout: about 5 % of the returns
    none = simulate_scan(
        caster, town, pose, 1.0, LidarConfig(dropout=0.0), np.random.default_rng(7)
    )
    assert len(a.points) / len(none.points) == pytest.approx(0.95, abs=0.01)
    # the moving car (x = 2, driving north) is seen only when it is passed in
    car = town.moving_cars.at(1.0).xy[0]
    T = pose(np.array([1.0]))[0]

    def near_car(scan):
        p = to_enu(scan.points[:, :3], T)
        return np.sum(np.linalg.norm(p[:, :2] - car, axis=1) < 1.5)

    static = simulate_scan(caster, town, pose, 1.0, cfg, np.random.default_rng(7))
    assert near_car(a) > near_car(static) + 30

"""Camera simulator: what a street camera sees, depth convention, shadows, determinism."""

from __future__ import annotations

import numpy as np

from sibcl_fg.data.calib import KittiCalib
from sibcl_fg.synth.camera_sim import camera_rays, render_camera
from sibcl_fg.synth.tiny import level_vehicle_pose
from sibcl_fg.synth.world import CLASSES

SUN = np.array([0.4, -0.5, 0.77])


def half_kitti():
    """KITTI image_02 intrinsics scaled to half size (621 x 188) for speed."""
    cal = KittiCalib()
    K = cal.K.copy()
    K[:2] *= 0.5
    K[:2, 2] -= 0.25  # c' = (c + 0.5) s - 0.5
    return cal, K, (621, 188)


def test_street_view_sky_on_top_road_at_bottom(town, caster):
    cal, K, size = half_kitti()
    T_cam = level_vehicle_pose(town, -40.0, -2.0, 0.0) @ cal.T_cam2imu
    np.testing.assert_allclose(T_cam[2, 3] - town.terrain.height(-40.0, -2.0), 1.65, atol=0.02)
    img, depth = render_camera(caster, town, T_cam, K, size, SUN, 1.0, np.random.default_rng(0))
    w, h = size
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    assert depth.shape == (h, w) and depth.dtype == np.float32
    top = depth[:5, w // 3 : 2 * w // 3]
    assert np.isinf(top).mean() > 0.95
    sky = img[:5, w // 3 : 2 * w // 3].reshape(-1, 3).astype(float).mean(0)
    assert sky[2] > sky[0] + 10 and sky.mean() > 100  # bright and blue
    # bottom centre: the road in front of the car, dark grey, a few metres away
    dirs, origin, _ = camera_rays(T_cam, K, size)
    rows = np.arange(h - 10, h)
    cols = np.arange(w // 2 - 40, w // 2 + 40)
    pix = (rows[:, None] * w + cols[None]).ravel()
    hits = caster.cast(origin[None], dirs[pix])
    assert np.mean(hits.class_id == CLASSES["road"]) > 0.9
    road = img[rows[0] :, cols[0] : cols[-1] + 1].reshape(-1, 3).astype(float)
    assert road.mean() < 110 and np.abs(road.mean(0) - road.mean()).max() < 12
    d = depth[rows[0] :, cols[0] : cols[-1] + 1]
    assert np.isfinite(d).all() and (d > 3).all() and (d < 8).all()


def test_depth_is_camera_z_and_unprojects_onto_the_ground(town, caster):
    cal, K, size = half_kitti()
    T_cam = level_vehicle_pose(town, -40.0, -2.0, 0.3) @ cal.T_cam2imu
    _, depth = render_camera(caster, town, T_cam, K, size, SUN, 1.0, None)
    w, h = size
    v, u = np.mgrid[h - 60 : h, 0:w]
    z = depth[v, u].ravel()
    ok = np.isfinite(z)
    p_cam = np.linalg.solve(K, np.stack([u.ravel(), v.ravel(), np.ones(u.size)])).T * z[:, None]
    p = p_cam[ok] @ T_cam[:3, :3].T + T_cam[:3, 3]
    hits = caster.cast(
        T_cam[:3, 3][None], p - T_cam[:3, 3], max_range=np.linalg.norm(p - T_cam[:3, 3], axis=1) + 1
    )
    # unprojected depths land on the hit surface (camera z, not the ray length)
    err = np.linalg.norm(hits.xyz - p, axis=1)
    assert np.median(err) < 1e-3 and np.mean(err < 0.01) > 0.99


def test_shadow_of_a_parked_car_seen_from_above(town, caster):
    # a camera 30 m above the road looking straight down (x east, y south, z down)
    car = town.parked_cars.xy[0]  # (-20, -3), 4.5 x 1.8 x 1.5 m, heading east
    T_cam = np.eye(4)
    T_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_cam[:3, 3] = [car[0], car[1] + 2.0, 30.0]
    K = np.array([[400.0, 0, 99.5], [0, 400.0, 99.5], [0, 0, 1]])
    sun = np.array([0.0, -0.6, 0.8])  # from the south: shadows fall to the north
    img, depth = render_camera(caster, town, T_cam, K, (200, 200), sun, 1.0, None)

    def pixel(x, y):
        p = T_cam[:3, :3].T @ (np.array([x, y, 0.0]) - T_cam[:3, 3])
        uv = K @ p
        return int(round(uv[1] / uv[2])), int(round(uv[0] / uv[2]))

    shade = img[pixel(car[0], car[1] + 1.15)].astype(float).mean()
    open_road = img[pixel(car[0] + 5.0, car[1] + 1.15)].astype(float).mean()
    assert open_road > 1.4 * shade
    r, c = pixel(*car)
    assert depth[r, c] < 30.0 - 1.2  # the car roof is above the road


def test_determinism_exposure_noise_and_dynamic_cars(town, caster):
    cal, K, size = half_kitti()
    T_cam = level_vehicle_pose(town, 2.0, -56.0, np.pi / 2) @ cal.T_cam2imu
    a, da = render_camera(caster, town, T_cam, K, size, SUN, 1.0, np.random.default_rng(5))
    b, db = render_camera(caster, town, T_cam, K, size, SUN, 1.0, np.random.default_rng(5))
    assert a.tobytes() == b.tobytes() and da.tobytes() == db.tobytes()
    c, _ = render_camera(caster, town, T_cam, K, size, SUN, 1.0, np.random.default_rng(6))
    assert c.tobytes() != a.tobytes()
    assert np.abs(c.astype(int) - a.astype(int)).mean() < 4  # noise is small
    dark, _ = render_camera(caster, town, T_cam, K, size, SUN, 0.5, np.random.default_rng(5))
    assert dark.mean() < 0.85 * a.mean()
    # the moving car drives north along x = 2 in front of this camera at t = 0
    mc = town.moving_cars.at(0.0)
    _, dd = render_camera(caster, town, T_cam, K, size, SUN, 1.0, None, dynamic=mc)
    closer = np.isfinite(dd) & (dd < np.where(np.isfinite(da), da, np.inf) - 0.5)
    assert closer.sum() > 200

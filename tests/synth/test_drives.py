"""Drives through generated towns: on the road, in the right lane, smooth, physical, on terrain."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sibcl_fg.data.calib import IMU_HEIGHT_M
from sibcl_fg.synth.drives import Drive, DriveConfig, generate_drives
from sibcl_fg.synth.tiny import tiny_town
from sibcl_fg.synth.town import ROAD_CLASSES, generate_town
from sibcl_fg.synth.world import CLASSES, Town, TownConfig

SEED = 3
SMALL = {"size_m": 200.0, "margin_m": 40.0, "ground_res_m": 0.2}
ROAD_IDS = [CLASSES[c] for c in ROAD_CLASSES]
EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M = 2.3, 0.9


@pytest.fixture(scope="module")
def suburb() -> Town:
    return generate_town(TownConfig(style="suburb", seed=SEED, **SMALL))


@pytest.fixture(scope="module")
def downtown() -> Town:
    return generate_town(TownConfig(style="downtown", seed=SEED, **SMALL))


@pytest.fixture(scope="module")
def rural() -> Town:
    return generate_town(TownConfig(style="rural", seed=SEED, **SMALL))


@pytest.fixture(scope="module")
def rural_drives(rural: Town) -> list[Drive]:
    return generate_drives(rural, 2, DriveConfig(n_frames=600, seed=1))


@pytest.fixture(scope="module")
def drives(suburb: Town) -> list[Drive]:
    return generate_drives(suburb, 2, DriveConfig(n_frames=300, seed=1))


@pytest.fixture(scope="module")
def long_drive(downtown: Town) -> Drive:
    return generate_drives(downtown, 1, DriveConfig(n_frames=1500, stop_prob=0.5, seed=2))[0]


def _cls(town: Town, xy: np.ndarray) -> np.ndarray:
    xmin, _, _, ymax = town.extent
    res = town.config.ground_res_m
    n = town.ground_class.shape[0]
    c = np.clip(np.floor((xy[:, 0] - xmin) / res), 0, n - 1).astype(int)
    r = np.clip(np.floor((ymax - xy[:, 1]) / res), 0, n - 1).astype(int)
    return town.ground_class[r, c]


def _case(which: str, request: pytest.FixtureRequest) -> tuple[Town, list[Drive]]:
    get = request.getfixturevalue
    if which == "suburb":
        return get("suburb"), get("drives")
    if which == "downtown":
        return get("downtown"), [get("long_drive")]
    return get("rural"), get("rural_drives")


def _yaw(T: np.ndarray) -> np.ndarray:
    return np.arctan2(T[:, 1, 0], T[:, 0, 0])


# ---------------------------------------------------------------------------------- basics
def test_deterministic_and_seeded(suburb: Town, drives: list[Drive]) -> None:
    again = generate_drives(suburb, 2, DriveConfig(n_frames=300, seed=1))
    for a, b in zip(drives, again, strict=True):
        np.testing.assert_array_equal(a.timestamps_s, b.timestamps_s)
        np.testing.assert_array_equal(a.T_imu2enu, b.T_imu2enu)
    other = generate_drives(suburb, 1, DriveConfig(n_frames=300, seed=2))[0]
    assert not np.allclose(other.T_imu2enu[:, :3, 3], drives[0].T_imu2enu[:, :3, 3])
    assert drives[0].name != drives[1].name


def test_frame_clock(drives: list[Drive]) -> None:
    for d in drives:
        ts = d.timestamps_s
        assert (
            ts.shape == (300,) and d.T_imu2enu.shape == (300, 4, 4) and d.speed_mps.shape == (300,)
        )
        assert ts[0] >= 0
        dt = np.diff(ts)
        assert np.all(np.abs(dt - 0.1) < 1e-3) and np.std(dt) > 0  # KITTI-like tiny jitter
        R = d.T_imu2enu[:, :3, :3]
        np.testing.assert_allclose(
            R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9
        )
        np.testing.assert_allclose(d.T_imu2enu[:, 3], np.broadcast_to([0, 0, 0, 1.0], (300, 4)))


def test_pose_at_matches_frames_and_is_continuous(drives: list[Drive]) -> None:
    d = drives[0]
    np.testing.assert_allclose(d.pose_at(d.timestamps_s), d.T_imu2enu, atol=1e-12)
    t = np.arange(d.timestamps_s[0] - 0.1, d.timestamps_s[-1] + 0.1, 0.001)
    T = d.pose_at(t)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert step.max() < 15.5 * 0.001 + 1e-6
    dyaw = np.abs(np.diff(np.unwrap(_yaw(T))))
    assert dyaw.max() < 1.5 * 0.001  # yaw rate below 1.5 rad/s
    # the heading follows the direction of motion
    v = d.velocity_at(t[::50])
    moving = np.linalg.norm(v[:, :2], axis=1) > 2.0
    head = np.arctan2(v[moving, 1], v[moving, 0])
    err = np.angle(np.exp(1j * (head - _yaw(T[::50][moving]))))
    assert np.degrees(np.abs(err)).max() < 2.0


def test_motion_derivatives(drives: list[Drive]) -> None:
    d = drives[1]
    t = d.timestamps_s
    v = d.velocity_at(t)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), d.speed_mps, atol=0.05)
    # finite differences of frame positions agree with the velocity
    p = d.T_imu2enu[:, :3, 3]
    vf = (p[2:] - p[:-2]) / (t[2:] - t[:-2])[:, None]
    assert np.median(np.linalg.norm(vf - v[1:-1], axis=1)) < 0.05
    w = d.angular_rate_at(t)
    yaw_rate = np.gradient(np.unwrap(_yaw(d.T_imu2enu)), t)
    assert np.median(np.abs(w[:, 2] - yaw_rate)) < 0.01
    assert np.all(np.isfinite(d.acceleration_at(t)))


# ---------------------------------------------------------------------------------- the road
@pytest.mark.parametrize("which", ["suburb", "downtown", "rural"])
def test_on_the_road_in_the_right_lane(which: str, request: pytest.FixtureRequest) -> None:
    town, ds = _case(which, request)
    cen = np.concatenate(town.roads.polylines)
    for d in ds:
        xy = d.T_imu2enu[:, :2, 3]
        assert np.mean(np.isin(_cls(town, xy), ROAD_IDS)) >= 0.99
        # densely in time, with the car's corners too
        t = np.linspace(d.timestamps_s[0], d.timestamps_s[-1], 5 * len(xy))
        T = d.pose_at(t)
        f, lft = T[:, :2, 0], T[:, :2, 1]
        for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            corner = T[:, :2, 3] + a * 1.8 * f + b * 0.8 * lft
            assert np.mean(np.isin(_cls(town, corner), ROAD_IDS)) >= 0.99
        # right of the centre line, about lane_offset_m from it, away from intersections
        dist = np.linalg.norm(xy[:, None] - cen[None, ::2], axis=-1)
        j = np.argmin(dist, axis=1)
        dmin = dist[np.arange(len(xy)), j]
        rel = xy - cen[::2][j]
        fwd = d.T_imu2enu[:, :2, 0]
        side = fwd[:, 0] * rel[:, 1] - fwd[:, 1] * rel[:, 0]  # > 0: left of the centre line
        lane = (dmin > 1.0) & (dmin < 3.0)
        assert lane.mean() > 0.6
        assert np.mean(side[lane] < 0) > 0.95
        assert abs(np.median(dmin[lane]) - 2.0) < 0.25


@pytest.mark.parametrize("which", ["suburb", "downtown"])
def test_no_collision_with_parked_cars(which: str, request: pytest.FixtureRequest) -> None:
    town, ds = _case(which, request)
    cars = town.parked_cars
    assert len(cars.xy) > 0
    for d in ds:
        t = np.linspace(d.timestamps_s[0], d.timestamps_s[-1], 3 * len(d.timestamps_s))
        T = d.pose_at(t)
        ego = T[:, :2, 3]
        for xy, yaw, size in zip(cars.xy, cars.yaw, cars.size_m, strict=True):
            rel = ego - xy
            c, s = math.cos(yaw), math.sin(yaw)
            dx = rel[:, 0] * c + rel[:, 1] * s
            dy = -rel[:, 0] * s + rel[:, 1] * c
            near = np.abs(dx) < size[0] / 2 + EGO_HALF_LENGTH_M
            hit = near & (np.abs(dy) < size[1] / 2 + EGO_HALF_WIDTH_M)
            assert not hit.any()


def test_speed_and_accelerations_bounded(drives, long_drive, rural_drives) -> None:
    cfg = DriveConfig()
    for d in [*drives, long_drive, *rural_drives]:
        assert d.speed_mps.min() >= 0 and d.speed_mps.max() <= 15.5
        t = np.linspace(d.timestamps_s[0], d.timestamps_s[-1], 4 * len(d.timestamps_s))
        a = d.acceleration_at(t)
        T = d.pose_at(t)
        a_lon = np.einsum("ni,ni->n", a, T[:, :3, 0])
        a_lat = np.einsum("ni,ni->n", a, T[:, :3, 1])
        assert np.abs(a_lat).max() < 1.1 * cfg.max_lat_acc_mps2
        assert np.abs(a_lon).max() < 1.15 * cfg.max_acc_mps2
        assert np.abs(a_lat).max() > 0.5  # it does turn
    assert long_drive.speed_mps.max() > 10.0


def test_stops_at_intersections(long_drive: Drive) -> None:
    d = long_drive
    assert len(d.stops_s) >= 1
    still = d.speed_mps < 0.01
    runs, n = [], 0
    for s in still:
        n = n + 1 if s else 0
        if n == 1:
            runs.append(0)
        if s:
            runs[-1] = n
    assert max(runs) >= 15  # at least 1.5 s standing (stop_s >= 2 s)
    for t0, t1 in d.stops_s:
        inside = (d.timestamps_s > t0 + 0.01) & (d.timestamps_s < t1 - 0.01)
        assert np.all(d.speed_mps[inside] < 1e-6)
        p = d.T_imu2enu[inside, :3, 3]
        if len(p) > 1:
            assert np.ptp(p, axis=0).max() < 1e-6


def test_long_drives_extend_their_routes(suburb: Town) -> None:
    d = generate_drives(suburb, 1, DriveConfig(n_frames=6000, seed=5))[0]
    assert len(d.timestamps_s) == 6000
    assert d.timestamps_s[-1] - d.timestamps_s[0] > 599.0
    xy = d.T_imu2enu[:, :2, 3]
    assert np.mean(np.isin(_cls(suburb, xy), ROAD_IDS)) >= 0.99
    assert np.linalg.norm(np.diff(xy, axis=0), axis=1).sum() > 2000.0
    half = suburb.config.size_m / 2
    assert np.all(np.abs(xy) < half + 15.0)  # inside the core: satellite patches fit


def test_drives_revisit_each_other(drives: list[Drive]) -> None:
    assert set(drives[0].route_edges) & set(drives[1].route_edges)
    a, b = drives[0].T_imu2enu[:, :2, 3], drives[1].T_imu2enu[:, :2, 3]
    d = np.min(np.linalg.norm(a[:, None] - b[None], axis=-1), axis=1)
    assert np.mean(d < 5.0) > 0.05


# ---------------------------------------------------------------------------------- terrain
def test_pose_sits_on_the_terrain(drives: list[Drive], long_drive: Drive, suburb, downtown):
    for town, ds in ((suburb, drives), (downtown, [long_drive])):
        for d in ds:
            p = d.T_imu2enu[:, :3, 3]
            R = d.T_imu2enu[:, :3, :3]
            ground = p - R[:, :, 2] * IMU_HEIGHT_M
            zt = town.terrain.height(ground[:, 0], ground[:, 1])
            assert np.abs(ground[:, 2] - zt).max() < 0.05
            zt_imu = town.terrain.height(p[:, 0], p[:, 1])
            assert np.abs(p[:, 2] - zt_imu - IMU_HEIGHT_M).max() < 0.05


def test_roll_and_pitch_follow_the_terrain(drives: list[Drive], suburb: Town) -> None:
    for d in drives:
        T = d.T_imu2enu
        R = T[:, :3, :3]
        pitch = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 0, 0], R[:, 1, 0]))
        roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
        assert np.degrees(np.abs(pitch)).max() < 5 and np.degrees(np.abs(roll)).max() < 5
        assert np.degrees(np.std(pitch)) > 0.05 and np.degrees(np.abs(roll)).max() > 0.05
        # nose up on an uphill road: pitch = -atan(terrain slope along the heading)
        f = T[:, :2, 0] / np.linalg.norm(T[:, :2, 0], axis=1, keepdims=True)
        ground = T[:, :3, 3] - R[:, :, 2] * IMU_HEIGHT_M
        a = ground[:, :2] + 1.35 * f
        b = ground[:, :2] - 1.35 * f
        slope = (
            suburb.terrain.height(a[:, 0], a[:, 1]) - suburb.terrain.height(b[:, 0], b[:, 1])
        ) / 2.7
        assert np.corrcoef(-np.tan(pitch), slope)[0, 1] > 0.8
        np.testing.assert_allclose(-np.tan(pitch), slope, atol=0.01)


# ---------------------------------------------------------------------------------- others
def test_tiny_town_drives_turn_at_dead_ends() -> None:
    town = tiny_town()
    d = generate_drives(town, 1, DriveConfig(n_frames=400))[0]
    xy = d.T_imu2enu[:, :2, 3]
    assert np.mean(np.isin(_cls(town, xy), ROAD_IDS)) >= 0.99
    assert np.all(np.abs(xy) < 60.0)


def test_fallback_interpolation_without_path(drives: list[Drive]) -> None:
    d = drives[0]
    bare = Drive(d.name, d.timestamps_s, d.T_imu2enu, d.speed_mps)
    np.testing.assert_allclose(bare.pose_at(d.timestamps_s), d.T_imu2enu, atol=1e-9)
    mid = 0.5 * (d.timestamps_s[10:20] + d.timestamps_s[11:21])
    diff = bare.pose_at(mid)[:, :3, 3] - d.pose_at(mid)[:, :3, 3]
    assert np.abs(diff).max() < 0.05

"""Tests of sibcl_fg.geometry.geodesy: Web Mercator, the devkit's local frame, OXTS poses."""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg.geometry.geodesy import (
    EARTH_RADIUS_M,
    MPP_EQUATOR_ZOOM0,
    OXTS_FIELDS,
    TILE_SIZE,
    LocalFrame,
    latlon_to_mercator,
    latlon_to_pixel,
    latlon_to_tile,
    mercator_scale,
    mercator_to_latlon,
    meters_per_pixel,
    oxts_to_poses,
    pixel_to_latlon,
    poses_to_oxts_latlon,
    tile_bounds,
)

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
OXTS_DIR = DATA / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0001_sync" / "oxts"
LAT0, LON0 = 49.015, 8.434  # KITTI, Karlsruhe


def _ground_error_m(lat_a, lon_a, lat_b, lon_b) -> np.ndarray:
    """Small angle differences (deg) -> metres on the ground."""
    lat_a, lon_a, lat_b, lon_b = (
        np.asarray(v, dtype=np.float64) for v in (lat_a, lon_a, lat_b, lon_b)
    )
    k = math.pi / 180.0 * EARTH_RADIUS_M
    dn = (lat_a - lat_b) * k
    de = (lon_a - lon_b) * k * np.cos(np.radians(lat_a))
    return np.hypot(dn, de)


def _haversine_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dphi, dlmb = p2 - p1, np.radians(lon2 - lon1)
    a = np.sin(dphi / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dlmb / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(a))


def _random_latlon(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-80, 80, n), rng.uniform(-179.9, 179.9, n)


def _rpy_reference(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (math.cos, math.sin))
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _synthetic_oxts(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    o = np.zeros((n, 30))
    o[:, 0] = LAT0 + rng.uniform(-0.005, 0.005, n)
    o[:, 1] = LON0 + rng.uniform(-0.005, 0.005, n)
    o[:, 2] = 110 + rng.uniform(-5, 5, n)
    o[:, 3] = rng.uniform(-0.3, 0.3, n)
    o[:, 4] = rng.uniform(-0.3, 0.3, n)
    o[:, 5] = rng.uniform(-math.pi + 1e-6, math.pi - 1e-6, n)
    return o


# --------------------------------------------------------------------------- Web Mercator
def test_constants() -> None:
    assert EARTH_RADIUS_M == 6378137.0
    assert MPP_EQUATOR_ZOOM0 == 156543.03392
    assert TILE_SIZE == 256
    # the paper's constant is 2 pi R / 256, rounded
    assert MPP_EQUATOR_ZOOM0 == pytest.approx(2 * math.pi * EARTH_RADIUS_M / 256, rel=1e-10)


def test_meters_per_pixel_kitti() -> None:
    assert float(meters_per_pixel(49.015, 18, 2)) == pytest.approx(0.19583, abs=1e-4)
    # defaults are the paper's zoom 18, scale 2; 1280 px cover ~250 m
    assert float(meters_per_pixel(49.015)) * 1280 == pytest.approx(250.7, abs=0.5)
    assert float(meters_per_pixel(0.0, 0, 1)) == pytest.approx(MPP_EQUATOR_ZOOM0)


def test_meters_per_pixel_batched_types() -> None:
    lat = np.array([[0.0, 49.015], [60.0, -60.0]])
    g = meters_per_pixel(lat, 18, 2)
    assert isinstance(g, np.ndarray) and g.shape == (2, 2) and g.dtype == np.float64
    np.testing.assert_allclose(g[1, 0], g[1, 1])
    np.testing.assert_allclose(g[1, 0], g[0, 0] / 2, rtol=1e-12)  # cos 60 = 1/2
    gt = meters_per_pixel(torch.tensor(lat, dtype=torch.float32), 18, 2)
    assert isinstance(gt, torch.Tensor) and gt.dtype == torch.float32
    np.testing.assert_allclose(gt.numpy(), g, rtol=1e-6)


def test_tile_known_values() -> None:
    lat, lon, z = 49.015, 8.43, 18
    # standard slippy-map formula, by hand
    n = 2**z
    x_ref = int((lon + 180.0) / 360.0 * n)
    lr = math.radians(lat)
    y_ref = int((1.0 - math.log(math.tan(lr) + 1.0 / math.cos(lr)) / math.pi) / 2.0 * n)
    assert (x_ref, y_ref) == (137210, 90009)
    tx, ty = latlon_to_tile(lat, lon, z)
    assert (int(tx), int(ty)) == (137210, 90009)
    assert tuple(int(v) for v in latlon_to_tile(10.0, -20.0, 0)) == (0, 0)
    assert tuple(int(v) for v in latlon_to_tile(0.0, 0.0, 1)) == (1, 1)
    assert tuple(int(v) for v in latlon_to_tile(0.001, -0.001, 1)) == (0, 0)
    # torch and batched
    tx, ty = latlon_to_tile(torch.tensor([49.015, 0.0]), torch.tensor([8.43, 0.0]), 18)
    assert tx.dtype == torch.int64 and tx.tolist() == [137210, 2**17]
    assert ty.tolist() == [90009, 2**17]


def test_tile_index_independent_of_scale_and_bounds() -> None:
    lat, lon = _random_latlon(50, seed=3)
    z = 17
    tx, ty = latlon_to_tile(lat, lon, z)
    for s in (1, 2):
        px, py = latlon_to_pixel(lat, lon, z, s)
        np.testing.assert_array_equal(np.floor(px / (TILE_SIZE * s)).astype(int), tx)
        np.testing.assert_array_equal(np.floor(py / (TILE_SIZE * s)).astype(int), ty)
    lat_n, lon_w, lat_s, lon_e = tile_bounds(tx, ty, z)
    assert np.all((lat_s <= lat) & (lat < lat_n) & (lon_w <= lon) & (lon < lon_e))
    # the whole world at zoom 0
    n, w, s, e = (float(v) for v in tile_bounds(0, 0, 0))
    assert (w, e) == (-180.0, 180.0)
    assert n == pytest.approx(85.0511287798, abs=1e-9) and s == pytest.approx(-n)


def test_latlon_to_pixel_known_values() -> None:
    px, py = latlon_to_pixel(0.0, 0.0, 0)
    assert (float(px), float(py)) == pytest.approx((128.0, 128.0))
    px, py = latlon_to_pixel(85.0511287798, -180.0, 3, 2)
    assert (float(px), float(py)) == pytest.approx((0.0, 0.0), abs=1e-6)
    px, _ = latlon_to_pixel(0.0, 90.0, 1, 2)
    assert float(px) == pytest.approx(0.75 * 256 * 2 * 2)


@pytest.mark.parametrize("zoom,scale", [(0, 1), (18, 2), (21, 1)])
def test_pixel_round_trip_numpy(zoom: int, scale: int) -> None:
    lat, lon = _random_latlon(1000)
    lat, lon = lat.reshape(10, 100), lon.reshape(10, 100)
    px, py = latlon_to_pixel(lat, lon, zoom, scale)
    assert px.shape == (10, 100)
    lat2, lon2 = pixel_to_latlon(px, py, zoom, scale)
    assert _ground_error_m(lat, lon, lat2, lon2).max() < 1e-3


def test_pixel_round_trip_torch_float64() -> None:
    lat, lon = (torch.from_numpy(v) for v in _random_latlon(500, seed=5))
    px, py = latlon_to_pixel(lat, lon, 18, 2)
    assert isinstance(px, torch.Tensor) and px.dtype == torch.float64
    lat2, lon2 = pixel_to_latlon(px, py, 18, 2)
    assert _ground_error_m(lat, lon, lat2.numpy(), lon2.numpy()).max() < 1e-3


def test_mercator_round_trip_and_relation_to_pixels() -> None:
    lat, lon = _random_latlon(1000, seed=7)
    s = mercator_scale(LAT0)
    assert float(s) == pytest.approx(math.cos(math.radians(LAT0)))
    mx, my = latlon_to_mercator(lat, lon, s)
    lat2, lon2 = mercator_to_latlon(mx, my, s)
    assert _ground_error_m(lat, lon, lat2, lon2).max() < 1e-3
    # Web Mercator pixels are the same projection: py = W/2 - my * W / (2 pi R s)
    w = 256 * 2**18 * 2
    px, py = latlon_to_pixel(lat, lon, 18, 2)
    k = w / (2 * math.pi * EARTH_RADIUS_M * s)
    np.testing.assert_allclose(px, w / 2 + mx * k, rtol=0, atol=1e-5)
    np.testing.assert_allclose(py, w / 2 - my * k, rtol=0, atol=1e-5)


# --------------------------------------------------------------------------- LocalFrame
def test_local_frame_basics() -> None:
    f = LocalFrame(LAT0, LON0, 110.0)
    assert f.scale == pytest.approx(math.cos(math.radians(LAT0)))
    np.testing.assert_allclose(f.to_local(LAT0, LON0, 110.0), [0, 0, 0], atol=1e-9)
    # axes: east, north, up
    e = f.to_local(LAT0, LON0 + 1e-3, 111.0)
    n = f.to_local(LAT0 + 1e-3, LON0)
    assert e[0] > 70 and abs(e[1]) < 1e-6 and e[2] == pytest.approx(1.0)
    assert n[1] > 100 and abs(n[0]) < 1e-9 and n[2] == 0.0
    assert LocalFrame(LAT0, LON0, scale=0.5).scale == 0.5


def test_local_frame_is_metric_near_origin() -> None:
    f = LocalFrame(LAT0, LON0)
    rng = np.random.default_rng(11)
    lat = LAT0 + rng.uniform(-0.004, 0.004, 200)
    lon = LON0 + rng.uniform(-0.006, 0.006, 200)
    xyz = f.to_local(lat, lon)
    d_local = np.linalg.norm(xyz[:, :2], axis=-1)
    d_true = _haversine_m(LAT0, LON0, lat, lon)
    # Mercator scaled by cos(lat0): relative scale error ~ tan(lat0) * dlat < 1e-4 within 500 m
    np.testing.assert_allclose(d_local, d_true, rtol=2e-4)


def test_local_frame_round_trip_batched() -> None:
    f = LocalFrame(LAT0, LON0, 112.0)
    rng = np.random.default_rng(2)
    lat = LAT0 + rng.uniform(-0.05, 0.05, (4, 50))
    lon = LON0 + rng.uniform(-0.05, 0.05, (4, 50))
    alt = rng.uniform(90, 130, (4, 50))
    xyz = f.to_local(lat, lon, alt)
    assert xyz.shape == (4, 50, 3)
    lat2, lon2, alt2 = f.to_latlon(xyz)
    assert _ground_error_m(lat, lon, lat2, lon2).max() < 1e-3
    np.testing.assert_allclose(alt2, alt, atol=1e-9)
    # torch float64, and (..., 2) input keeps the origin's altitude
    xyz_t = f.to_local(torch.from_numpy(lat), torch.from_numpy(lon), torch.from_numpy(alt))
    assert isinstance(xyz_t, torch.Tensor) and xyz_t.dtype == torch.float64
    np.testing.assert_allclose(xyz_t.numpy(), xyz, atol=1e-9)
    lat3, lon3, alt3 = f.to_latlon(xyz_t[..., :2])
    assert _ground_error_m(lat, lon, lat3.numpy(), lon3.numpy()).max() < 1e-3
    assert torch.all(alt3 == 112.0)


@pytest.mark.parametrize("zoom,scale", [(18, 2), (19, 1)])
def test_local_frame_to_pixel_is_affine(zoom: int, scale: int) -> None:
    f = LocalFrame(LAT0, LON0)
    rng = np.random.default_rng(4)
    xy = rng.uniform(-500, 500, (3, 400, 2))
    px, py = f.to_pixel(xy, zoom, scale)
    px0, py0 = latlon_to_pixel(LAT0, LON0, zoom, scale)
    gamma0 = float(meters_per_pixel(LAT0, zoom, scale))
    np.testing.assert_allclose(px, px0 + xy[..., 0] / gamma0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(py, py0 - xy[..., 1] / gamma0, rtol=0, atol=1e-6)
    # and it is the Web Mercator projection of the local point's lat/lon
    lat, lon, _ = f.to_latlon(xy)
    px2, py2 = latlon_to_pixel(lat, lon, zoom, scale)
    np.testing.assert_allclose(px, px2, rtol=0, atol=1e-6)
    np.testing.assert_allclose(py, py2, rtol=0, atol=1e-6)
    # inverse
    np.testing.assert_allclose(f.from_pixel(px, py, zoom, scale), xy, rtol=0, atol=1e-6)
    assert f.pixel_gamma(zoom, scale) == pytest.approx(gamma0, rel=1e-9)


def test_local_frame_to_pixel_autograd_slope() -> None:
    f = LocalFrame(LAT0, LON0)
    xy = torch.tensor([[12.0, -30.0], [400.0, 250.0]], dtype=torch.float64, requires_grad=True)
    px, py = f.to_pixel(xy, 18, 2)
    (gx,) = torch.autograd.grad(px.sum(), xy, retain_graph=True)
    (gy,) = torch.autograd.grad(py.sum(), xy)
    g0 = float(meters_per_pixel(LAT0, 18, 2))
    torch.testing.assert_close(gx, torch.tensor([[1 / g0, 0.0]] * 2, dtype=torch.float64))
    torch.testing.assert_close(gy, torch.tensor([[0.0, -1 / g0]] * 2, dtype=torch.float64))


# --------------------------------------------------------------------------- OXTS
def test_oxts_fields() -> None:
    assert len(OXTS_FIELDS) == 30 and len(set(OXTS_FIELDS)) == 30
    assert OXTS_FIELDS[:6] == ("lat", "lon", "alt", "roll", "pitch", "yaw")
    assert OXTS_FIELDS.index("vf") == 8 and OXTS_FIELDS.index("wu") == 22


def test_oxts_fields_match_dataformat() -> None:
    path = OXTS_DIR / "dataformat.txt"
    if not path.exists():
        pytest.skip(f"real KITTI data not found at {path} (../shared/data is absent)")
    names = [ln.split(":")[0].strip() for ln in path.read_text().splitlines() if ":" in ln]
    assert len(names) == 30
    # the devkit's file lists the z acceleration as a second "ay" (its description says z)
    assert names[13] == "ay"
    assert [n for i, n in enumerate(names) if i != 13] == [
        n for i, n in enumerate(OXTS_FIELDS) if i != 13
    ]


def test_oxts_to_poses_rotation_and_origin() -> None:
    o = _synthetic_oxts(20)
    T = oxts_to_poses(o)
    assert isinstance(T, np.ndarray) and T.shape == (20, 4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[0, :3, 3], 0.0, atol=1e-9)
    np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (20, 1)))
    for i in range(20):
        np.testing.assert_allclose(T[i, :3, :3], _rpy_reference(*o[i, 3:6]), atol=1e-12)
    frame = LocalFrame.from_oxts(o)
    np.testing.assert_allclose(T[:, :3, 3], frame.to_local(o[:, 0], o[:, 1], o[:, 2]), atol=1e-9)
    # heading convention: yaw = 90 deg points the imu's x axis north
    o1 = o[:1].copy()
    o1[0, 3:6] = (0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(oxts_to_poses(o1)[0, :3, 0], [0, 1, 0], atol=1e-12)


def test_oxts_to_poses_frame_relative_and_torch() -> None:
    o = _synthetic_oxts(15, seed=8)
    frame = LocalFrame(LAT0, LON0, 100.0)
    T = oxts_to_poses(o, frame)
    np.testing.assert_allclose(T[:, :3, 3], frame.to_local(o[:, 0], o[:, 1], o[:, 2]), atol=1e-9)
    T_rel = oxts_to_poses(o, relative_to_first=True)
    np.testing.assert_allclose(T_rel[0], np.eye(4), atol=1e-12)
    T_def = oxts_to_poses(o)
    np.testing.assert_allclose(T_rel, np.linalg.inv(T_def[0]) @ T_def, atol=1e-9)
    Tt = oxts_to_poses(torch.from_numpy(o).float(), frame)
    assert isinstance(Tt, torch.Tensor) and Tt.dtype == torch.float64
    # float32 lat/lon carry ~1e-6 deg of rounding: compare at that level
    np.testing.assert_allclose(Tt.numpy(), T, atol=0.5)
    Tt64 = oxts_to_poses(torch.from_numpy(o).reshape(3, 5, 30), frame)
    assert Tt64.shape == (3, 5, 4, 4)
    np.testing.assert_allclose(Tt64.reshape(15, 4, 4).numpy(), T, atol=1e-9)


def test_poses_to_oxts_round_trip() -> None:
    o = _synthetic_oxts(30, seed=9)
    frame = LocalFrame(LAT0, LON0, 105.0)
    lat, lon, alt, roll, pitch, yaw = poses_to_oxts_latlon(oxts_to_poses(o, frame), frame)
    assert _ground_error_m(o[:, 0], o[:, 1], lat, lon).max() < 1e-3
    np.testing.assert_allclose(alt, o[:, 2], atol=1e-9)
    np.testing.assert_allclose(np.stack([roll, pitch, yaw], -1), o[:, 3:6], atol=1e-12)
    out = poses_to_oxts_latlon(torch.from_numpy(oxts_to_poses(o, frame)), frame)
    assert all(isinstance(v, torch.Tensor) for v in out)
    np.testing.assert_allclose(out[5].numpy(), o[:, 5], atol=1e-12)


# --------------------------------------------------------------------------- real data
def _read_oxts_dir(path: Path) -> np.ndarray:
    files = sorted((path / "data").glob("*.txt"))
    return np.array([[float(v) for v in f.read_text().split()] for f in files])


def _read_timestamps(path: Path) -> np.ndarray:
    """Seconds since the first stamp, keeping the nanoseconds (a float epoch would not)."""
    stamps = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        whole, frac = line.strip().split(".")
        stamps.append((dt.datetime.strptime(whole, "%Y-%m-%d %H:%M:%S"), int(frac.ljust(9, "0"))))
    t0, ns0 = stamps[0]
    return np.array([(t - t0).total_seconds() + (ns - ns0) * 1e-9 for t, ns in stamps])


def test_real_drive_0001_path_and_heading() -> None:
    if not OXTS_DIR.exists():
        pytest.skip(f"real KITTI OXTS log not found at {OXTS_DIR} (../shared/data is absent)")
    o = _read_oxts_dir(OXTS_DIR)
    t = _read_timestamps(OXTS_DIR / "timestamps.txt")
    assert o.shape == (108, 30) and t.shape == (108,)
    assert np.all(np.diff(t) > 0.05) and np.all(np.diff(t) < 0.15)  # ~10 Hz
    T = oxts_to_poses(o)
    np.testing.assert_allclose(T[0, :3, 3], 0.0, atol=1e-9)
    length = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=-1).sum()
    vf = o[:, OXTS_FIELDS.index("vf")]
    length_vf = np.sum(0.5 * (vf[1:] + vf[:-1]) * np.diff(t))
    assert length == pytest.approx(106.97, abs=0.05)
    assert length_vf == pytest.approx(107.56, abs=0.05)
    assert abs(length - length_vf) / length_vf < 0.02
    # heading change of the poses (from their rotations) vs the integrated yaw rate
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    dyaw = math.degrees(yaw[-1] - yaw[0])
    wu = o[:, OXTS_FIELDS.index("wu")]
    dyaw_wu = math.degrees(np.sum(0.5 * (wu[1:] + wu[:-1]) * np.diff(t)))
    assert dyaw == pytest.approx(-8.27, abs=0.01)
    assert abs(dyaw - dyaw_wu) < 2.0
    # and the poses go back to the logged lat/lon
    frame = LocalFrame.from_oxts(o)
    lat, lon, alt, *_ = poses_to_oxts_latlon(T, frame)
    assert _ground_error_m(o[:, 0], o[:, 1], lat, lon).max() < 1e-3

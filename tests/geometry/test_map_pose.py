"""Tests for sibcl_fg.geometry.map_pose: SE(2) algebra, SE(3) lift, error decomposition."""

import math

import numpy as np
import pytest
import torch

from sibcl_fg.geometry.map_pose import MapPose, heading_of, lateral_longitudinal, pose_errors
from sibcl_fg.geometry.pose import Pose, euler_zyx_to_R

SHAPES = [(), (5,), (2, 3)]
# camera axes in the IMU frame: cam x (right) = -y_imu, cam y (down) = -z_imu, cam z = x_imu
R_CAM2IMU = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)


def random_map_pose(shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    xy = 50 * torch.randn(*shape, 2, generator=g, dtype=torch.float64)
    yaw = (torch.rand(shape, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    return MapPose.from_xy_yaw(xy, yaw)


def assert_map_close(a, b, atol=1e-9):
    torch.testing.assert_close(a.xy, b.xy, atol=atol, rtol=0)
    # compare yaw on the circle
    torch.testing.assert_close(torch.cos(a.yaw), torch.cos(b.yaw), atol=atol, rtol=0)
    torch.testing.assert_close(torch.sin(a.yaw), torch.sin(b.yaw), atol=atol, rtol=0)


@pytest.mark.parametrize("shape", SHAPES)
def test_se3_round_trip(shape):
    m = random_map_pose(shape, seed=1)
    g = torch.Generator().manual_seed(2)
    roll, pitch = (0.2 * torch.randn(shape, generator=g, dtype=torch.float64) for _ in range(2))
    T = m.to_se3(roll, pitch, height=112.5)
    assert T.shape == torch.Size(shape)
    torch.testing.assert_close(T.R, euler_zyx_to_R(roll, pitch, m.yaw))
    torch.testing.assert_close(T.t[..., :2], m.xy)
    torch.testing.assert_close(T.t[..., 2], torch.full(shape, 112.5, dtype=torch.float64))
    assert_map_close(MapPose.from_se3(T), m)
    # the vehicle's forward axis heading equals the yaw for any roll / pitch
    torch.testing.assert_close(heading_of(T.R, 0), m.yaw)


@pytest.mark.parametrize("shape", SHAPES)
def test_compose_between_inverse(shape):
    a, b = random_map_pose(shape, seed=3), random_map_pose(shape, seed=4)
    d = a.between(b)
    assert_map_close(a.compose(d), b)
    assert_map_close(a.between(a.compose(d)), d)
    assert_map_close(a.compose(a.inv()), MapPose.identity(shape, dtype=torch.float64))
    assert_map_close(a.inv().between(MapPose.identity(shape, dtype=torch.float64)), a)
    assert ((d.yaw > -math.pi) & (d.yaw <= math.pi)).all()
    # consistent with SE(3) for zero roll / pitch
    assert_map_close(MapPose.from_se3(a.to_se3() @ d.to_se3()), b)
    assert_map_close(MapPose.from_se3(a.to_se3().inv() @ b.to_se3()), d)
    torch.testing.assert_close(a.inv().to_se3().data, a.to_se3().inv().data)


def test_compose_known_values():
    a = MapPose([1.0, 2.0, math.pi / 2])  # at (1, 2) heading north
    d = MapPose([3.0, 1.0, 0.25])  # 3 m forward, 1 m left
    out = a.compose(d)
    # forward = north, left = west
    torch.testing.assert_close(out.data, torch.tensor([0.0, 5.0, math.pi / 2 + 0.25]))


def test_perturb():
    north = MapPose(torch.tensor([10.0, 20.0, math.pi / 2], dtype=torch.float64))
    moved = north.perturb(1.0, 0.0)
    torch.testing.assert_close(moved.xy, torch.tensor([11.0, 20.0], dtype=torch.float64))
    moved = north.perturb(0.0, 2.0, 0.1)
    torch.testing.assert_close(moved.xy, torch.tensor([10.0, 22.0], dtype=torch.float64))
    assert moved.yaw.item() == pytest.approx(math.pi / 2 + 0.1)
    east = MapPose([0.0, 0.0, 0.0])
    torch.testing.assert_close(east.perturb(1.0, 0.0).xy, torch.tensor([0.0, -1.0]))
    # batched, equals a body-frame compose with (lon, -lat)
    m = random_map_pose((4,), seed=5)
    lat = torch.tensor([1.0, -2.0, 0.5, 0.0], dtype=torch.float64)
    lon = torch.tensor([0.0, 3.0, -1.0, 2.0], dtype=torch.float64)
    dyaw = torch.tensor([0.1, -0.2, 3.0, 0.0], dtype=torch.float64)
    p = m.perturb(lat, lon, dyaw)
    assert_map_close(p, m.compose(MapPose(torch.stack([lon, -lat, dyaw], -1))))
    # the decomposition recovers the offsets
    l2, f2 = lateral_longitudinal(p.xy - m.xy, m.yaw)
    torch.testing.assert_close(l2, lat)
    torch.testing.assert_close(f2, lon)


def test_lateral_longitudinal_hand_cases():
    cases = [
        # heading, (de, dn), (lateral, longitudinal)
        (0.0, (0.0, 1.0), (-1.0, 0.0)),  # heading east, error north: to the left
        (0.0, (2.0, 0.0), (0.0, 2.0)),  # heading east, error east: ahead
        (math.pi / 2, (1.0, 0.0), (1.0, 0.0)),  # heading north, error east: to the right
        (math.pi, (0.0, 1.0), (1.0, 0.0)),  # heading west, error north: to the right
        (math.pi / 4, (1.0, 1.0), (0.0, math.sqrt(2))),
    ]
    for h, d, (lat, lon) in cases:
        out = lateral_longitudinal(np.array(d), h)
        assert isinstance(out[0], np.ndarray | np.floating)
        np.testing.assert_allclose(out, (lat, lon), atol=1e-12)
        out_t = lateral_longitudinal(
            torch.tensor(d, dtype=torch.float64), torch.tensor(h, dtype=torch.float64)
        )
        assert isinstance(out_t[0], torch.Tensor)
        np.testing.assert_allclose([o.item() for o in out_t], (lat, lon), atol=1e-12)
    # batched: norm is preserved
    rng = np.random.default_rng(6)
    d, h = rng.normal(size=(7, 2)), rng.uniform(-4, 4, size=7)
    lat, lon = lateral_longitudinal(d, h)
    np.testing.assert_allclose(lat**2 + lon**2, (d**2).sum(-1))


def test_heading_of_camera_axes():
    m = MapPose(torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64))
    R_cam2enu = m.to_se3().R @ R_CAM2IMU
    assert heading_of(R_cam2enu, 2).item() == pytest.approx(0.7)  # forward
    assert heading_of(R_cam2enu, 0).item() == pytest.approx(0.7 - math.pi / 2)  # right
    assert heading_of(m.to_se3().R.numpy(), 1) == pytest.approx(0.7 + math.pi / 2)  # left


def test_pose_errors():
    gt = random_map_pose((6,), seed=7)
    lat = torch.tensor([1.5, -0.5, 0.0, 2.0, -3.0, 0.1], dtype=torch.float64)
    lon = torch.tensor([-2.0, 0.0, 1.0, 0.3, 0.0, -0.1], dtype=torch.float64)
    dyaw = torch.tensor([0.1, -0.05, 0.0, 1.0, -1.0, 0.01], dtype=torch.float64)
    est = gt.perturb(lat, lon, dyaw)
    err = pose_errors(est, gt)
    torch.testing.assert_close(err["lateral"], lat)
    torch.testing.assert_close(err["longitudinal"], lon)
    torch.testing.assert_close(err["yaw_deg"], torch.rad2deg(dyaw))
    # numpy in, numpy out, with an explicit (camera) heading
    err_np = pose_errors(est.numpy(), gt.numpy(), heading_gt=gt.yaw.numpy())
    assert isinstance(err_np["lateral"], np.ndarray)
    np.testing.assert_allclose(err_np["lateral"], lat.numpy(), atol=1e-12)
    # yaw error is wrapped across +-pi
    a = MapPose([0.0, 0.0, math.pi - 0.01])
    b = MapPose([0.0, 0.0, -math.pi + 0.01])
    assert pose_errors(b, a)["yaw_deg"].item() == pytest.approx(math.degrees(0.02), abs=1e-4)
    assert pose_errors(a, b)["yaw_deg"].item() == pytest.approx(-math.degrees(0.02), abs=1e-4)


def test_containers():
    m = random_map_pose((3, 2), seed=8)
    assert len(m) == 3 and m[0].shape == (2,) and m[..., 1].shape == (3,)
    assert MapPose.stack([m[0], m[1]]).shape == (2, 2)
    mn = MapPose.from_numpy(m.numpy())
    assert mn.dtype == torch.float64
    torch.testing.assert_close(mn.data, m.data)
    assert m.to(torch.float32).dtype == torch.float32
    assert "MapPose" in repr(m) and "yaw" in repr(m[0, 0])
    assert MapPose.from_xy_yaw(torch.zeros(4, 2), 0.5).shape == (4,)
    assert isinstance(m.to_se3(), Pose)
    with pytest.raises(ValueError):
        MapPose(torch.zeros(4))

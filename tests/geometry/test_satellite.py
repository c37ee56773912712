"""Tests of sibcl_fg.geometry.satellite: the paper's satellite frame, projection and Jacobians."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sibcl_fg.geometry.geodesy import meters_per_pixel
from sibcl_fg.geometry.satellite import (
    R_ENU2SAT,
    T_ENU2SAT,
    J_uv_pose,
    SatelliteProjection,
    body_to_sat_uv,
    enu_to_sat_xy,
    sat_patch_extent_m,
    sat_to_enu_xy,
    yaw_from_sat,
    yaw_to_sat,
)

F64 = torch.float64


def _per_point_jacobian(fn, x: torch.Tensor) -> torch.Tensor:
    """Autograd Jacobian of a point-wise map (..., N, k) -> (..., N, m) as (..., N, m, k)."""
    y = fn(x)
    rows = []
    for j in range(y.shape[-1]):
        (g,) = torch.autograd.grad(y[..., j].sum(), x, retain_graph=True)
        rows.append(g)
    return torch.stack(rows, dim=-2)


def _rz2(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


# --------------------------------------------------------------------------- frames
def test_enu2sat_is_a_proper_rotation() -> None:
    assert np.linalg.det(R_ENU2SAT) == pytest.approx(1.0)
    np.testing.assert_allclose(R_ENU2SAT @ R_ENU2SAT.T, np.eye(3))
    np.testing.assert_allclose(T_ENU2SAT[:3, :3], R_ENU2SAT)
    np.testing.assert_allclose(T_ENU2SAT[:3, 3], 0.0)
    with pytest.raises(ValueError):
        R_ENU2SAT[0, 0] = 2.0  # read-only constant


def test_enu_sat_xy() -> None:
    xy = np.array([[3.0, 4.0], [-1.0, 2.0]])
    np.testing.assert_allclose(enu_to_sat_xy(xy), [[3.0, -4.0], [-1.0, -2.0]])
    np.testing.assert_allclose(sat_to_enu_xy(enu_to_sat_xy(xy)), xy)
    p = torch.randn(2, 5, 3, dtype=F64)
    out = enu_to_sat_xy(p)
    assert isinstance(out, torch.Tensor) and out.shape == p.shape
    torch.testing.assert_close(out, p @ torch.tensor(R_ENU2SAT).T)
    with pytest.raises(ValueError):
        enu_to_sat_xy(np.zeros((2, 4)))


def test_yaw_to_sat_flips_sign() -> None:
    for a in (0.3, -1.2, 2.9):
        R = np.eye(3)
        R[:2, :2] = _rz2(a)
        R_sat = R_ENU2SAT @ R @ R_ENU2SAT.T
        np.testing.assert_allclose(R_sat[:2, :2], _rz2(yaw_to_sat(a)), atol=1e-12)
        assert yaw_from_sat(yaw_to_sat(a)) == a
    torch.testing.assert_close(yaw_to_sat(torch.tensor([0.5])), torch.tensor([-0.5]))


# --------------------------------------------------------------------------- projection
def test_from_patch_kitti() -> None:
    proj = SatelliteProjection.from_patch(49.015, 1280)
    assert proj.shape == () and proj.dtype == F64
    assert float(proj.gamma) == pytest.approx(0.19583, abs=1e-4)
    torch.testing.assert_close(proj.c, torch.tensor([639.5, 639.5], dtype=F64))
    torch.testing.assert_close(proj.size, torch.tensor([1280.0, 1280.0], dtype=F64))
    assert float(sat_patch_extent_m(proj)[0]) == pytest.approx(250.7, abs=0.5)
    # batched latitudes, non-square patch
    lat = torch.tensor([0.0, 49.015, 60.0], dtype=F64)
    pb = SatelliteProjection.from_patch(lat, (640, 480), zoom=19, scale=1)
    assert pb.shape == (3,) and pb.data.shape == (3, 5)
    torch.testing.assert_close(pb.gamma, meters_per_pixel(lat, 19, 1))
    torch.testing.assert_close(pb.c, torch.tensor([[319.5, 239.5]] * 3, dtype=F64))
    assert pb[1].shape == () and float(pb[1].gamma) == float(pb.gamma[1])
    assert pb.float().dtype == torch.float32 and pb.float().double().dtype == F64
    assert len(pb) == 3


def test_project_eq1_and_unproject() -> None:
    proj = SatelliteProjection.from_gamma(0.2, 101)  # c = 50
    xyz = torch.tensor([[[0.0, 0.0, 5.0], [2.0, -1.0, -3.0], [-10.0, 10.0, 0.0]]], dtype=F64)
    uv = proj.project(xyz)
    expect = torch.tensor([[[50.0, 50.0], [60.0, 45.0], [0.0, 100.0]]], dtype=F64)
    torch.testing.assert_close(uv, expect)
    torch.testing.assert_close(proj.project(xyz[..., :2]), expect)  # z is ignored
    torch.testing.assert_close(proj.unproject(uv), xyz[..., :2])
    # numpy in, numpy out
    uv_np = proj.project(xyz.numpy())
    assert isinstance(uv_np, np.ndarray)
    np.testing.assert_allclose(uv_np, expect.numpy())
    assert isinstance(proj.unproject(uv_np), np.ndarray)


def test_project_batched_broadcast() -> None:
    lat = torch.tensor([10.0, 49.015], dtype=F64)
    proj = SatelliteProjection.from_patch(lat, 512)
    xy = torch.randn(2, 7, 2, dtype=F64) * 30
    uv = proj.project(xy)
    assert uv.shape == (2, 7, 2)
    for b in range(2):
        torch.testing.assert_close(uv[b], xy[b] / proj.gamma[b] + proj.c[b])
    torch.testing.assert_close(proj.unproject(uv), xy)


def test_sat_pixels_agree_with_enu_axes() -> None:
    proj = SatelliteProjection.from_gamma(0.5, 200)
    # 10 m north and 5 m east of the centre: up (smaller v) and right in the image
    uv = proj.project(enu_to_sat_xy(np.array([[5.0, 10.0]])))
    np.testing.assert_allclose(uv, [[99.5 + 10.0, 99.5 - 20.0]])


def test_J_uv_xy_matches_autograd_batched() -> None:
    lat = torch.tensor([[0.0, 30.0, 49.015], [55.0, 60.0, 70.0]], dtype=F64)
    proj = SatelliteProjection.from_patch(lat, 640)
    xy = (torch.randn(2, 3, 9, 2, dtype=F64) * 50).requires_grad_(True)
    J_auto = _per_point_jacobian(proj.project, xy)  # (2, 3, 9, 2, 2)
    J = proj.J_uv_xy()
    assert J.shape == (2, 3, 2, 2)
    torch.testing.assert_close(J[..., None, :, :].expand_as(J_auto), J_auto, atol=1e-6, rtol=0)
    # with z in the input: zero column
    xyz = (torch.randn(2, 3, 4, 3, dtype=F64)).requires_grad_(True)
    J3 = _per_point_jacobian(proj.project, xyz)
    torch.testing.assert_close(J3[..., :2], J[..., None, :, :].expand(2, 3, 4, 2, 2))
    assert torch.all(J3[..., 2] == 0)


def test_valid() -> None:
    proj = SatelliteProjection.from_gamma(1.0, (10, 6))
    uv = torch.tensor(
        [[0.0, 0.0], [9.0, 5.0], [-0.01, 2.0], [9.01, 2.0], [4.0, 5.5], [4.5, 2.5]], dtype=F64
    )
    assert proj.valid(uv).tolist() == [True, True, False, False, False, True]
    assert proj.valid(uv, margin=1.0).tolist() == [False, False, False, False, False, True]
    assert isinstance(proj.valid(uv.numpy()), np.ndarray)
    pb = SatelliteProjection.from_gamma(torch.ones(2, dtype=F64), torch.tensor([[10.0, 6.0]] * 2))
    assert pb.valid(uv[None].expand(2, -1, -1)).shape == (2, 6)


def test_crop() -> None:
    proj = SatelliteProjection.from_patch(49.015, 1280)
    crop = proj.crop((100, 300), (512, 256))
    torch.testing.assert_close(crop.size, torch.tensor([512.0, 256.0], dtype=F64))
    xy = torch.randn(1, 20, 2, dtype=F64) * 40
    torch.testing.assert_close(
        crop.project(xy), proj.project(xy) - torch.tensor([100.0, 300.0], dtype=F64)
    )
    assert float(crop.gamma) == float(proj.gamma)
    # a batched crop of a batched projection
    pb = SatelliteProjection.from_patch(torch.tensor([40.0, 50.0], dtype=F64), 256)
    cb = pb.crop(torch.tensor([[0.0, 0.0], [10.0, 20.0]], dtype=F64), (128, 128))
    assert cb.shape == (2,)
    torch.testing.assert_close(cb.c[1], pb.c[1] - torch.tensor([10.0, 20.0], dtype=F64))


def test_scale_is_an_image_resize() -> None:
    proj = SatelliteProjection.from_patch(49.015, 1280)
    half = proj.scale(0.5)
    torch.testing.assert_close(half.size, torch.tensor([640.0, 640.0], dtype=F64))
    torch.testing.assert_close(half.c, torch.tensor([319.5, 319.5], dtype=F64))  # still centred
    torch.testing.assert_close(half.gamma, proj.gamma * 2)
    xy = torch.randn(3, 2, dtype=F64) * 60
    torch.testing.assert_close(half.project(xy), (proj.project(xy) + 0.5) * 0.5 - 0.5)
    # a batched factor
    pb = SatelliteProjection.from_patch(torch.tensor([40.0, 50.0], dtype=F64), 256)
    sb = pb.scale(torch.tensor([0.25, 2.0], dtype=F64))
    torch.testing.assert_close(sb.size[:, 0], torch.tensor([64.0, 512.0], dtype=F64))
    torch.testing.assert_close(sb.gamma, pb.gamma / torch.tensor([0.25, 2.0], dtype=F64))


# --------------------------------------------------------------------------- 3-DoF pose
def test_body_to_sat_uv_by_hand() -> None:
    proj = SatelliteProjection.from_gamma(0.5, 201)  # c = 100
    pose = torch.tensor([10.0, 5.0, math.pi / 2], dtype=F64)  # heading north
    pts = torch.tensor([[2.0, 0.0, 1.7], [0.0, 1.0, 0.0]], dtype=F64)  # 2 m ahead, 1 m left
    uv = body_to_sat_uv(pts, pose, proj)
    # ENU (10, 7) and (9, 5) -> sat (10, -7), (9, -5)
    expect = torch.tensor([[100 + 20.0, 100 - 14.0], [100 + 18.0, 100 - 10.0]], dtype=F64)
    torch.testing.assert_close(uv, expect)
    # agrees with the composition of the frame helpers
    Rp = pts[:, :2] @ torch.from_numpy(_rz2(math.pi / 2)).T + pose[:2]
    torch.testing.assert_close(proj.project(enu_to_sat_xy(Rp)), uv)


def test_J_uv_pose_matches_autograd_batched() -> None:
    torch.manual_seed(0)
    lat = torch.tensor([[45.0, 49.015, 52.0], [10.0, 20.0, 30.0]], dtype=F64)
    proj = SatelliteProjection.from_patch(lat, 1280)
    pts = torch.randn(2, 3, 11, 3, dtype=F64) * 20
    pose = torch.cat(
        [torch.randn(2, 3, 2, dtype=F64) * 8, torch.rand(2, 3, 1, dtype=F64) * 6 - 3], dim=-1
    ).requires_grad_(True)
    uv = body_to_sat_uv(pts, pose, proj)
    assert uv.shape == (2, 3, 11, 2)
    rows = []
    for j in range(2):
        (g,) = torch.autograd.grad(uv[..., j].sum(), pose, retain_graph=True, allow_unused=False)
        rows.append(g)  # (2, 3, 3): summed over points, so also check a per-point version below
    J = J_uv_pose(pts, pose.detach(), proj)
    assert J.shape == (2, 3, 11, 2, 3)
    torch.testing.assert_close(J.sum(-3), torch.stack(rows, dim=-2), atol=1e-6, rtol=0)
    # per point: expand the pose over the points so that each point has its own leaf
    pose_pp = pose.detach()[..., None, :].expand(2, 3, 11, 3).clone().requires_grad_(True)

    def f(p: torch.Tensor) -> torch.Tensor:
        return body_to_sat_uv(pts[..., None, :], p, proj[..., None])[..., 0, :]

    J_auto = _per_point_jacobian(f, pose_pp)
    torch.testing.assert_close(J, J_auto, atol=1e-6, rtol=0)


def test_J_uv_pose_is_the_eq7_chain_and_numpy() -> None:
    proj = SatelliteProjection.from_gamma(torch.tensor([0.2, 0.3], dtype=F64), 512)
    pts = np.random.default_rng(0).normal(size=(2, 6, 3)) * 10
    pose = np.array([[1.0, -2.0, 0.4], [0.0, 3.0, -2.0]])
    J = J_uv_pose(pts, pose, proj)
    assert isinstance(J, np.ndarray) and J.shape == (2, 6, 2, 3)
    for b in range(2):
        R = _rz2(pose[b, 2])
        Rp = pts[b, :, :2] @ R.T
        J_enu = np.zeros((6, 2, 3))
        J_enu[:, 0, 0] = J_enu[:, 1, 1] = 1.0
        J_enu[:, 0, 2], J_enu[:, 1, 2] = -Rp[:, 1], Rp[:, 0]
        chain = proj.J_uv_xy()[b].numpy() @ np.diag([1.0, -1.0]) @ J_enu
        np.testing.assert_allclose(J[b], chain, atol=1e-12)
    # float32 inputs stay float32
    Jf = J_uv_pose(torch.from_numpy(pts).float(), torch.from_numpy(pose).float(), proj.float())
    assert Jf.dtype == torch.float32
    np.testing.assert_allclose(Jf.numpy(), J, rtol=1e-5, atol=1e-5)

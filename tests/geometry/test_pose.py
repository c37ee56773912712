"""Tests for sibcl_fg.geometry.pose: SE(3) identities, Rodrigues, Euler angles, wrapping."""

import math

import numpy as np
import pytest
import torch

from sibcl_fg.geometry.pose import (
    Pose,
    R_to_euler_zyx,
    euler_zyx_to_R,
    rot_x,
    rot_y,
    rot_z,
    skew,
    so3_exp,
    wrap_angle,
)

SHAPES = [(), (5,), (2, 3)]


def random_pose(shape, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    aa = torch.randn(*shape, 3, generator=g, dtype=dtype)
    t = 10 * torch.randn(*shape, 3, generator=g, dtype=dtype)
    return Pose.from_aa(aa, t)


@pytest.mark.parametrize("shape", SHAPES)
def test_compose_inverse_transform(shape):
    A, B = random_pose(shape, seed=1), random_pose(shape, seed=2)
    p = torch.randn(*shape, 7, 3, dtype=torch.float64)
    torch.testing.assert_close((A @ B).transform(p), A.transform(B.transform(p)))
    torch.testing.assert_close(A.inv().transform(A.transform(p)), p)
    eye = Pose.identity(shape, dtype=torch.float64)
    torch.testing.assert_close((A @ A.inv()).data, eye.data)
    torch.testing.assert_close((A.inv() @ A).data, eye.data)
    torch.testing.assert_close((A @ B).inv().data, (B.inv() @ A.inv()).data)
    torch.testing.assert_close(
        A.R @ A.R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(*shape, 3, 3)
    )
    assert (A @ B).shape == torch.Size(shape)
    assert A.transform(p).shape == p.shape
    # T_a2b * p_a is transform
    torch.testing.assert_close(A * p, A.transform(p))


@pytest.mark.parametrize("shape", SHAPES)
def test_4x4_round_trip(shape):
    A = random_pose(shape, seed=3)
    T = A.to_4x4()
    assert T.shape == (*shape, 4, 4)
    torch.testing.assert_close(
        T[..., 3, :], torch.tensor([0, 0, 0, 1.0], dtype=T.dtype).expand(*shape, 4)
    )
    torch.testing.assert_close(Pose.from_4x4(T).data, A.data)
    np.testing.assert_allclose(Pose.from_4x4(A.numpy()).data.numpy(), A.data.numpy())
    # homogeneous matrix product is composition
    B = random_pose(shape, seed=4)
    torch.testing.assert_close((A @ B).to_4x4(), A.to_4x4() @ B.to_4x4())


def test_transform_broadcasting():
    A = random_pose((5,), seed=5)
    cloud = torch.randn(11, 3, dtype=torch.float64)  # one cloud shared by all poses
    out = A.transform(cloud)
    assert out.shape == (5, 11, 3)
    torch.testing.assert_close(out[2], A[2].transform(cloud))
    single = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    assert A.transform(single).shape == (5, 3)
    torch.testing.assert_close(A.transform(single)[3], A.R[3] @ single + A.t[3])
    per_pose = torch.randn(5, 3, dtype=torch.float64)
    out = A.transform(per_pose[:, None, :])[:, 0]
    torch.testing.assert_close(out, (A.R @ per_pose[..., None])[..., 0] + A.t)
    # a single pose against a batch of clouds
    clouds = torch.randn(2, 4, 3, dtype=torch.float64)
    torch.testing.assert_close(A[0].transform(clouds)[1], A[0].transform(clouds[1]))
    # numpy points are accepted
    np.testing.assert_allclose(A[0].transform(cloud.numpy()).numpy(), A[0].transform(cloud))


def test_from_aa_matches_matrix_exp():
    g = torch.Generator().manual_seed(6)
    axes = torch.nn.functional.normalize(
        torch.randn(8, 3, generator=g, dtype=torch.float64), dim=-1
    )
    angles = torch.tensor(
        [0.0, 1e-12, 1e-7, 1e-4, 0.3, 2.0, math.pi - 1e-6, 5.0], dtype=torch.float64
    )
    aa = axes * angles[:, None]
    R = Pose.from_aa(aa, torch.zeros(3)).R
    torch.testing.assert_close(R, torch.linalg.matrix_exp(skew(aa)), atol=1e-12, rtol=0)
    angle, dist = Pose.from_aa(aa, torch.zeros(3, dtype=torch.float64)).magnitude()
    expected = torch.where(angles > math.pi, 2 * math.pi - angles, angles)
    torch.testing.assert_close(angle, expected, atol=1e-9, rtol=0)
    assert (dist == 0).all()


def test_from_aa_float32_and_gradient():
    aa = torch.tensor([[0.0, 0.0, 0.0], [1e-5, -2e-5, 3e-6], [0.4, -0.2, 0.9]])
    R = so3_exp(aa)
    assert R.dtype == torch.float32 and torch.isfinite(R).all()
    torch.testing.assert_close(R, torch.linalg.matrix_exp(skew(aa)), atol=1e-6, rtol=0)
    # gradient is finite and correct at, near and away from zero
    x = aa.double().requires_grad_()
    assert torch.autograd.gradcheck(so3_exp, (x,))
    grad0 = torch.autograd.functional.jacobian(so3_exp, torch.zeros(3, dtype=torch.float64))
    for i, e in enumerate(torch.eye(3, dtype=torch.float64)):
        torch.testing.assert_close(grad0[..., i], skew(e))


def test_magnitude_and_identity():
    P = Pose.from_aa(torch.tensor([0.0, 0.0, 0.5]), torch.tensor([3.0, 4.0, 0.0]))
    angle, dist = P.magnitude()
    assert angle.item() == pytest.approx(0.5, abs=1e-6)
    assert dist.item() == pytest.approx(5.0)
    Id = Pose.identity((2, 3))
    assert Id.shape == (2, 3) and Id.dtype == torch.get_default_dtype()
    torch.testing.assert_close(Id.R, torch.eye(3).expand(2, 3, 3, 3))


def test_containers_and_conversions():
    A = random_pose((4, 2), seed=7)
    assert len(A) == 4
    assert A[1].shape == (2,)
    assert A[1, 0].shape == ()
    assert A[..., 1].shape == (4,)
    torch.testing.assert_close(A[..., 1].data, A.data[:, 1])
    assert A[torch.tensor([True, False, True, False])].shape == (2, 2)
    S = Pose.stack([A[0], A[1], A[2]])
    assert S.shape == (3, 2)
    torch.testing.assert_close(S.data, A.data[:3])
    assert Pose.stack([A[0], A[1]], dim=-1).shape == (2, 2)
    assert A.to(torch.float32).dtype == torch.float32
    assert A.numpy().shape == (4, 2, 4, 4)
    assert "Pose" in repr(A) and "Pose" in repr(A[0, 0])
    with pytest.raises(TypeError):
        len(A[0, 0])
    with pytest.raises(ValueError):
        Pose(torch.zeros(5, 11))
    with pytest.raises(TypeError):
        A * A


def test_from_Rt_broadcast_and_numpy():
    R = rot_z(np.array([0.1, 0.2, 0.3]))
    P = Pose.from_Rt(R, np.array([1.0, 2.0, 3.0]))
    assert P.shape == (3,) and P.dtype == torch.float64
    torch.testing.assert_close(P.t, torch.tensor([[1.0, 2.0, 3.0]] * 3, dtype=torch.float64))
    P32 = Pose.from_Rt(torch.eye(3), [0, 0, 1])
    assert P32.dtype == torch.float32


def test_elementary_rotations():
    # x-axis rotated by +90 deg about z points to y (right-handed, CCW)
    e = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(rot_z(math.pi / 2) @ e, [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rot_y(math.pi / 2) @ np.array([0, 0, 1.0]), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rot_x(math.pi / 2) @ np.array([0, 1.0, 0]), [0, 0, 1], atol=1e-15)
    a = np.linspace(-3, 3, 6).reshape(2, 3)
    assert isinstance(rot_x(a), np.ndarray) and rot_x(a).shape == (2, 3, 3, 3)
    ta = torch.as_tensor(a, dtype=torch.float32)
    assert isinstance(rot_y(ta), torch.Tensor) and rot_y(ta).dtype == torch.float32
    np.testing.assert_allclose(rot_y(ta).numpy(), rot_y(a), atol=1e-6)
    for rot in (rot_x, rot_y, rot_z):
        torch.testing.assert_close(
            rot(torch.tensor(0.7)), so3_exp(torch.eye(3)[[rot_x, rot_y, rot_z].index(rot)] * 0.7)
        )


def test_euler_round_trip():
    rng = np.random.default_rng(8)
    roll = rng.uniform(-math.pi, math.pi, 100)
    pitch = rng.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3, 100)
    yaw = rng.uniform(-math.pi, math.pi, 100)
    R = euler_zyx_to_R(roll, pitch, yaw)
    np.testing.assert_allclose(R, rot_z(yaw) @ rot_y(pitch) @ rot_x(roll))
    r2, p2, y2 = R_to_euler_zyx(R)
    np.testing.assert_allclose(np.stack([r2, p2, y2]), np.stack([roll, pitch, yaw]), atol=1e-9)
    # torch path, float32
    Rt = euler_zyx_to_R(*(torch.as_tensor(v, dtype=torch.float32) for v in (roll, pitch, yaw)))
    out = torch.stack(R_to_euler_zyx(Rt))
    np.testing.assert_allclose(out.numpy(), np.stack([roll, pitch, yaw]), atol=1e-3)
    # gimbal lock still reconstructs the rotation
    for p in (math.pi / 2, -math.pi / 2):
        Rg = euler_zyx_to_R(0.3, p, -1.1)
        np.testing.assert_allclose(euler_zyx_to_R(*R_to_euler_zyx(Rg)), Rg, atol=1e-9)


def test_wrap_angle():
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 2 * math.pi, 7.0, -7.0])
    w = wrap_angle(a)
    assert isinstance(w, np.ndarray)
    assert ((w > -math.pi) & (w <= math.pi)).all()
    np.testing.assert_allclose(w[:6], [0, math.pi, math.pi, math.pi, math.pi, 0], atol=1e-12)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    wt = wrap_angle(torch.as_tensor(a, dtype=torch.float32))
    assert isinstance(wt, torch.Tensor) and wt.dtype == torch.float32
    assert ((wt > -math.pi) & (wt <= math.pi)).all()
    np.testing.assert_allclose(wt.numpy(), w, atol=1e-5)
    assert float(wrap_angle(-math.pi)) == pytest.approx(math.pi)

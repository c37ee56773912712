"""Tests for sibcl_fg.geometry.camera: projection, Jacobian, validity, resizing, cropping."""

import numpy as np
import pytest
import torch

from sibcl_fg.geometry.camera import Camera

# KITTI 2011_09_26 image_02 intrinsics
K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def kitti_camera(dtype=torch.float64):
    return Camera.from_K(torch.as_tensor(K_KITTI, dtype=dtype), 1242, 375)


def random_points(shape, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(*shape, 3, generator=g, dtype=dtype) * torch.tensor(
        [5.0, 2.0, 1.0], dtype=dtype
    )
    p[..., 2] = p[..., 2].abs() * 10 + 1
    return p


def test_from_K_round_trip():
    cam = kitti_camera()
    np.testing.assert_allclose(cam.K.numpy(), K_KITTI)
    np.testing.assert_allclose(cam.numpy(), [1242, 375, 721.5377, 721.5377, 609.5593, 172.854])
    torch.testing.assert_close(cam.size, torch.tensor([1242.0, 375.0], dtype=torch.float64))
    cams = Camera.from_K(np.stack([K_KITTI] * 3), 1242, 375)
    assert cams.shape == (3,) and cams.K.shape == (3, 3, 3) and cams.dtype == torch.float64
    assert len(cams) == 3 and cams[1].shape == () and cams.to(torch.float32).dtype == torch.float32
    assert Camera.stack([cams[0], cams[2]]).shape == (2,)
    assert "Camera" in repr(cams) and "1242x375" in repr(cam)


def test_project_matches_K():
    cam = kitti_camera()
    p = random_points((20,))
    uv, _ = cam.project(p)
    h = p @ cam.K.T
    torch.testing.assert_close(uv, h[:, :2] / h[:, 2:])
    # the principal point is where the optical axis lands
    uv0, valid0 = cam.project(torch.tensor([[0.0, 0.0, 5.0]], dtype=torch.float64))
    torch.testing.assert_close(uv0[0], cam.c)
    assert valid0.item()


@pytest.mark.parametrize("shape", [(50,), (3, 50)])
def test_J_project_matches_autograd(shape):
    cams = Camera.stack(
        [kitti_camera(), kitti_camera().scale(0.5), kitti_camera().crop(10, 5, 600, 300)]
    )
    cam = cams if len(shape) == 2 else cams[0]
    p = random_points(shape, seed=1)
    p[..., :3, 2] = torch.tensor([-1.0, 0.0, 1e-5], dtype=torch.float64)  # clamped depths
    J = cam.J_project(p)
    assert J.shape == (*shape, 2, 3)
    full = torch.autograd.functional.jacobian(lambda x: cam.project(x)[0], p)
    n = p[..., 0].numel()
    full = full.reshape(n, 2, n, 3)
    idx = torch.arange(n)
    J_ad = full[idx, :, idx, :].reshape(*shape, 2, 3)
    torch.testing.assert_close(J, J_ad, atol=1e-6, rtol=1e-9)
    # uv of one point only depends on that point
    off = full.clone()
    off[idx, :, idx, :] = 0
    assert off.abs().max() == 0


def test_validity_mask():
    cam = kitti_camera()
    w, h = 1242, 375
    uv_in = torch.tensor(
        [[0.0, 0.0], [w - 1.0, h - 1.0], [-0.5, -0.5], [w - 0.5, h - 0.5]], dtype=torch.float64
    )
    uv_out = torch.tensor(
        [[-0.51, 10.0], [10.0, -0.6], [w - 0.49, 10.0], [10.0, h - 0.4]], dtype=torch.float64
    )
    d = torch.full((4,), 7.0, dtype=torch.float64)
    _, valid = cam.project(cam.unproject(uv_in, d))
    assert valid.all()
    _, valid = cam.project(cam.unproject(uv_out, d))
    assert not valid.any()
    behind = torch.tensor(
        [[0.0, 0.0, -5.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1e-6]], dtype=torch.float64
    )
    uv, valid = cam.project(behind)
    assert not valid.any()
    assert torch.isfinite(uv).all()
    # a point behind the camera whose mirrored projection would fall inside is still invalid
    uv, valid = cam.project(torch.tensor([[0.0, 0.0, -1e-9]], dtype=torch.float64))
    assert torch.isfinite(uv).all() and not valid.any()


@pytest.mark.parametrize("s", [0.5, (0.25, 0.5), 2.0])
def test_scale_keeps_pixel_centres(s):
    cam = kitti_camera()
    p = random_points((30,), seed=2)
    sc = cam.scale(s)
    sxy = torch.as_tensor(s, dtype=torch.float64).expand(2)
    torch.testing.assert_close(sc.size, cam.size * sxy)
    uv, _ = cam.project(p)
    uv_s, _ = sc.project(p)
    torch.testing.assert_close(uv_s, (uv + 0.5) * sxy - 0.5)
    # image corners (pixel edges) map to image corners
    corner = torch.tensor([[cam.size[0] - 0.5, cam.size[1] - 0.5]], dtype=torch.float64)
    p_c = cam.unproject(corner, torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(sc.project(p_c)[0], sc.size[None] - 0.5)


def test_crop_shifts_uv():
    cam = kitti_camera()
    p = random_points((30,), seed=3)
    cr = cam.crop(100, 20, 400, 200)
    torch.testing.assert_close(cr.size, torch.tensor([400.0, 200.0], dtype=torch.float64))
    uv, _ = cam.project(p)
    uv_c, valid_c = cr.project(p)
    torch.testing.assert_close(uv_c, uv - torch.tensor([100.0, 20.0], dtype=torch.float64))
    inside = (uv[:, 0] >= 99.5) & (uv[:, 0] <= 499.5) & (uv[:, 1] >= 19.5) & (uv[:, 1] <= 219.5)
    assert torch.equal(valid_c, inside & (p[:, 2] > 0))
    # batched crop offsets
    crs = cam.crop(torch.tensor([0.0, 10.0]), torch.tensor([0.0, 5.0]), 100, 100)
    assert crs.shape == (2,)
    torch.testing.assert_close(crs.c[1], cam.c - torch.tensor([10.0, 5.0], dtype=torch.float64))


def test_unproject_round_trip():
    cams = Camera.stack([kitti_camera(), kitti_camera().scale((0.5, 0.25))])
    g = torch.Generator().manual_seed(4)
    uv = torch.rand(2, 40, 2, generator=g, dtype=torch.float64) * 300
    depth = torch.rand(2, 40, generator=g, dtype=torch.float64) * 50 + 0.5
    p = cams.unproject(uv, depth)
    assert p.shape == (2, 40, 3)
    torch.testing.assert_close(p[..., 2], depth)
    torch.testing.assert_close(cams.project(p)[0], uv)
    # float32 camera
    cam32 = kitti_camera(torch.float32)
    uv32 = uv[0].float()
    # float32 round-off is relative to |uv - c| + |c| ~ 1e3 px
    uv32_back = cam32.project(cam32.unproject(uv32, 10.0))[0]
    torch.testing.assert_close(uv32_back, uv32, atol=1e-3, rtol=0)

"""Training augmentations: seeded photometric jitter, satellite rotation with consistent poses."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sibcl_fg.data.augment import (
    Augmentation,
    AugmentConfig,
    PhotometricConfig,
    adjust_hue,
    photometric,
    rotate_about,
    rotate_satellite,
    sat_uv_of_points,
)
from sibcl_fg.data.calib import KittiCalib
from sibcl_fg.data.sample import Sample, collate_samples
from sibcl_fg.geometry.camera import Camera
from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.geometry.pose import Pose
from sibcl_fg.geometry.satellite import SatelliteProjection

S = 256


def smooth_image(seed: int, size: int, cells: int = 12) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, cells, cells, generator=g)
    return F.interpolate(coarse, size=(size, size), mode="bicubic", align_corners=True)[0].clamp(
        0, 1
    )


def make_sample(seed: int = 0) -> Sample:
    g = torch.Generator().manual_seed(seed)
    calib = KittiCalib()
    n = 2000
    # points on the ground in front of the camera (x right, y down ~1.65 m, z forward)
    pts = torch.stack(
        [
            torch.rand(n, generator=g) * 30 - 15,
            1.65 + 0.1 * torch.rand(n, generator=g),
            torch.rand(n, generator=g) * 35 + 3,
        ],
        -1,
    ).double()
    return Sample(
        image=torch.rand(3, 64, 128, generator=g),
        camera=Camera.from_K(torch.as_tensor(calib.K) / 8, 155, 47),
        points_cam=pts,
        points_mask=torch.ones(n, dtype=torch.bool),
        satellite=smooth_image(seed, S),
        sat_proj=SatelliteProjection.from_gamma(0.2, S),
        sat_center_latlon=torch.tensor([49.0, 8.4], dtype=torch.float64),
        T_cam2imu=Pose.from_4x4(torch.as_tensor(calib.T_cam2imu)),
        roll_pitch=torch.tensor([0.01, -0.02], dtype=torch.float64),
        pose_gt=MapPose(torch.tensor([3.0, -2.0, 0.4], dtype=torch.float64)),
        pose_init=MapPose(torch.tensor([8.0, 1.0, 0.2], dtype=torch.float64)),
        timestamp=torch.tensor(1.0e9, dtype=torch.float64),
        ids={"dataset": "test", "frame": f"{seed:010d}"},
    )


def bilinear(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """(3, H, W) sampled at (N, 2) pixels (pixel-centre convention) -> (N, 3)."""
    _, H, W = image.shape
    grid = torch.stack([2 * uv[:, 0] / (W - 1) - 1, 2 * uv[:, 1] / (H - 1) - 1], -1)
    out = F.grid_sample(image[None], grid[None, None].float(), align_corners=True)
    return out[0, :, 0].T


def test_rotated_satellite_keeps_points_on_the_same_content():
    s = make_sample()
    s = replace(s, points_mask=s.sat_proj.valid(sat_uv_of_points(s)))
    before = bilinear(s.satellite, sat_uv_of_points(s))
    for deg in (7.0, -25.0, 90.0, 170.0):
        r = rotate_satellite(s, math.radians(deg))
        uv = sat_uv_of_points(r)
        m = r.points_mask
        assert m.sum() > 0.6 * s.points_mask.sum()
        after = bilinear(r.satellite, uv)
        err = (after[m] - before[m]).abs()
        q99 = torch.quantile(err.max(1).values, 0.99)  # the crop edge mixes in black padding
        assert err.mean() < 0.005 and q99 < 0.02, (deg, err.mean(), q99)
        # the old pose on the rotated crop does not match: the test has teeth
        stale = bilinear(r.satellite, sat_uv_of_points(replace(r, pose_gt=s.pose_gt)))
        assert (stale[m] - before[m]).abs().mean() > 5 * err.mean()


def test_rotation_is_a_rigid_motion_of_the_local_frame():
    s = make_sample()
    a = math.radians(30.0)
    r = rotate_satellite(s, a)
    c, sn = math.cos(a), math.sin(a)
    R = torch.tensor([[c, -sn], [sn, c]], dtype=torch.float64)
    torch.testing.assert_close(r.pose_gt.xy, R @ s.pose_gt.xy)
    assert float(r.pose_gt.yaw - s.pose_gt.yaw) == approx(a)
    # the prior keeps its offset in the vehicle frame
    torch.testing.assert_close(
        s.pose_gt.between(s.pose_init).data, r.pose_gt.between(r.pose_init).data
    )
    # camera positions rotate with the frame; heights, roll and pitch do not change
    t_old, t_new = s.T_cam2enu().t, r.T_cam2enu().t
    torch.testing.assert_close(t_new[:2], R @ t_old[:2])
    torch.testing.assert_close(t_new[2], t_old[2])
    assert r.ids["sat_rotation_rad"] == approx(a)
    # the reference pixel stays at its place (and so does its lat/lon)
    torch.testing.assert_close(r.sat_proj.data, s.sat_proj.data)
    torch.testing.assert_close(r.sat_center_latlon, s.sat_center_latlon)


def approx(x: float):
    return pytest.approx(x, abs=1e-9)


def test_rotate_about_direction_and_identity():
    img = torch.zeros(1, 101, 101)
    img[0, 50, 80] = 1.0  # 30 px east of the centre
    c = torch.tensor([50.0, 50.0])
    torch.testing.assert_close(rotate_about(img, c, 0.0), img)
    north = rotate_about(img, c, math.pi / 2)  # counter-clockwise: east -> north (up)
    v, u = np.unravel_index(int(north[0].argmax()), north[0].shape)
    assert (u, v) == (50, 20)


def test_rotate_about_matches_the_per_pixel_formula_off_centre_and_non_square():
    img = smooth_image(4, 64)[:, :40, :]  # (3, 40, 64)
    cu, cv, a = 20.3, 14.6, math.radians(33.0)
    out = rotate_about(img, torch.tensor([cu, cv]), a)
    v, u = torch.meshgrid(torch.arange(40.0), torch.arange(64.0), indexing="ij")
    su = math.cos(a) * (u - cu) - math.sin(a) * (v - cv) + cu
    sv = math.sin(a) * (u - cu) + math.cos(a) * (v - cv) + cv
    ref = bilinear(img, torch.stack([su.ravel(), sv.ravel()], -1)).T.reshape(3, 40, 64)
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=0)


def test_points_leaving_the_rotated_crop_are_masked():
    s = make_sample()
    # put the vehicle near a corner so that a rotation moves some points out of the crop
    s = replace(s, pose_gt=MapPose(torch.tensor([19.0, 19.0, 0.8], dtype=torch.float64)))
    uv0 = sat_uv_of_points(s)
    s = replace(s, points_mask=s.sat_proj.valid(uv0))
    r = rotate_satellite(s, math.radians(45.0))
    assert r.points_mask.sum() < s.points_mask.sum()
    assert bool(r.sat_proj.valid(sat_uv_of_points(r))[r.points_mask].all())


def test_photometric_is_seeded_bounded_and_separate():
    img = torch.rand(3, 40, 60, generator=torch.Generator().manual_seed(1))
    cfg = PhotometricConfig(brightness=0.4, contrast=0.4, saturation=0.4, hue=0.1, gamma=0.3,
                            noise_std=0.05)  # fmt: skip
    a, b, c = photometric(img, cfg, 5), photometric(img, cfg, 5), photometric(img, cfg, 6)
    torch.testing.assert_close(a, b)
    assert (a - c).abs().mean() > 1e-3 and (a - img).abs().mean() > 1e-3
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    assert a.shape == img.shape and a.dtype == img.dtype
    torch.testing.assert_close(photometric(img, replace(cfg, p=0.0), 5), img)
    off = PhotometricConfig(0, 0, 0, 0, 0, 0)
    torch.testing.assert_close(photometric(img, off, 3), img)
    # the input is never modified, whichever steps run
    before = img.clone()
    for only in (PhotometricConfig(0, 0, 0, 0, 0.3, 0), PhotometricConfig(0, 0, 0, 0, 0, 0.1)):
        assert not torch.equal(photometric(img, only, 4), before)
    torch.testing.assert_close(img, before, atol=0, rtol=0)


def test_hue_and_saturation_leave_grey_alone_and_full_turn_is_identity():
    img = torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(adjust_hue(img, 1.0), img, atol=1e-5, rtol=0)
    grey = torch.full((3, 8, 8), 0.4)
    cfg = PhotometricConfig(brightness=0, contrast=0, saturation=0.5, hue=0.2, gamma=0,
                            noise_std=0)  # fmt: skip
    out = photometric(grey, cfg, 11)
    torch.testing.assert_close(out, grey, atol=1e-5, rtol=0)


def test_augmentation_reproducible_and_batchable():
    aug = Augmentation(AugmentConfig(sat_rotation_deg=20.0, seed=3))
    s = make_sample()
    seed = aug.seed_for("2030_01_01/x/0000000001.png", epoch=2)
    assert seed == aug.seed_for("2030_01_01/x/0000000001.png", epoch=2)
    assert seed != aug.seed_for("2030_01_01/x/0000000001.png", epoch=3)
    a, b = aug(s, seed), aug(s, seed)
    torch.testing.assert_close(a.image, b.image)
    torch.testing.assert_close(a.satellite, b.satellite)
    torch.testing.assert_close(a.pose_gt.data, b.pose_gt.data)
    assert abs(a.ids["sat_rotation_rad"]) <= math.radians(20.0)
    # ground and satellite are jittered with different draws
    assert not torch.equal(a.image, s.image) and not torch.equal(a.satellite, s.satellite)
    no_rot = Augmentation(AugmentConfig(sat_rotation_deg=0.0))(s, 1)
    assert no_rot.ids["sat_rotation_rad"] == 0.0
    batch = collate_samples([a, no_rot])
    assert batch.satellite.shape == (2, 3, S, S)
    assert Augmentation(AugmentConfig(enabled=False))(s, 1) is s

"""Initial-pose sampling: bounds, reproducibility, offset directions, HighlyAccurate lines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sibcl_fg.data.sampling import (
    InitPoseConfig,
    apply_offset,
    frame_rng,
    sample_init_offset,
    split_offsets_to_init,
)
from sibcl_fg.geometry.map_pose import MapPose, pose_errors


def test_offsets_uniform_within_the_box():
    cfg = InitPoseConfig()
    keys = [f"2011_09_26/2011_09_26_drive_0001_sync/{i:010d}.png" for i in range(3000)]
    off = np.array([sample_init_offset(k, cfg) for k in keys])
    bounds = np.array([10.0, 10.0, math.radians(30.0)])
    assert np.all(np.abs(off) <= bounds)
    # uniform: mean ~0, std = half-width / sqrt(3), each quartile holds ~1/4
    assert np.all(np.abs(off.mean(0)) < 0.05 * bounds)
    np.testing.assert_allclose(off.std(0), bounds / math.sqrt(3), rtol=0.05)
    for j in range(3):
        counts = np.histogram(off[:, j], bins=4, range=(-bounds[j], bounds[j]))[0]
        assert np.all(np.abs(counts - 750) < 100), counts
    # the three components are independent draws
    assert abs(np.corrcoef(off.T)[0, 1]) < 0.1 and abs(np.corrcoef(off.T)[0, 2]) < 0.1


def test_offsets_reproducible_per_frame_and_seed():
    cfg = InitPoseConfig(lateral_m=5.0, longitudinal_m=2.0, yaw_deg=15.0, seed=3)
    key = "2030_01_13/2030_01_13_drive_0001_sync/0000000002.png"
    a = sample_init_offset(key, cfg)
    assert a == sample_init_offset(key, cfg)
    assert a == sample_init_offset(key, InitPoseConfig(5.0, 2.0, 15.0, seed=3))
    assert a != sample_init_offset(key, InitPoseConfig(5.0, 2.0, 15.0, seed=4))
    assert a != sample_init_offset(key.replace("02.png", "03.png"), cfg)
    assert abs(a[0]) <= 5.0 and abs(a[1]) <= 2.0 and abs(a[2]) <= math.radians(15.0)
    assert sample_init_offset(key, InitPoseConfig(0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0)
    # other streams of the same frame are independent of the offset's
    assert not np.allclose(
        frame_rng(key, 3, 1).uniform(-1, 1, 3), frame_rng(key, 3).uniform(-1, 1, 3)
    )
    with pytest.raises(ValueError, match="distribution"):
        sample_init_offset(key, InitPoseConfig(distribution="gauss"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lateral_m"):
        sample_init_offset(key, InitPoseConfig(lateral_m=-1.0))


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 2.3, -1.0])
def test_apply_offset_directions(yaw):
    gt = MapPose(np.array([10.0, -5.0, yaw]))
    h = np.array([math.cos(yaw), math.sin(yaw)])  # forward
    right = np.array([math.sin(yaw), -math.cos(yaw)])
    p = apply_offset(gt, 2.0, 0.0, 0.0)
    np.testing.assert_allclose(p.numpy()[:2], gt.numpy()[:2] + 2.0 * right, atol=1e-9)
    p = apply_offset(gt, 0.0, 3.0, 0.0)
    np.testing.assert_allclose(p.numpy()[:2], gt.numpy()[:2] + 3.0 * h, atol=1e-9)
    p = apply_offset(gt, 1.5, -4.0, 0.2)
    err = pose_errors(p, gt)
    assert float(err["lateral"]) == pytest.approx(1.5) and float(err["longitudinal"]) == (
        pytest.approx(-4.0)
    )
    assert float(err["yaw_deg"]) == pytest.approx(math.degrees(0.2))
    # heading north: right is east
    north = apply_offset(MapPose(np.array([0.0, 0.0, math.pi / 2])), 1.0, 0.0, 0.0)
    np.testing.assert_allclose(north.numpy()[:2], [1.0, 0.0], atol=1e-12)


def test_split_offsets_to_init_values():
    d_lat, d_lon, d_yaw = split_offsets_to_init([0.5, -0.25, 1.0])
    assert (d_lat, d_lon) == pytest.approx((-5.0, -10.0))
    assert d_yaw == pytest.approx(-math.radians(10.0))
    assert split_offsets_to_init(np.zeros(3)) == (0.0, 0.0, 0.0)
    assert split_offsets_to_init([1, 1, 1], scale=(5.0, 2.0, 15.0)) == pytest.approx(
        (2.0, -5.0, -math.radians(15.0))
    )
    with pytest.raises(ValueError):
        split_offsets_to_init([1.0, 2.0])


def _blob_centre(img: np.ndarray, channel: int) -> np.ndarray:
    w = img[..., channel].astype(np.float64)
    w = np.where(w > 60, w, 0.0)
    ys, xs = np.mgrid[: img.shape[0], : img.shape[1]]
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


@pytest.mark.parametrize(
    "heading,abc", [(0.7, (0.5, -0.25, 0.8)), (-2.0, (-0.6, 0.9, -0.5)), (2.9, (0.1, 0.3, 0.0))]
)
def test_split_offsets_reproduce_highly_accurate_prior(heading, abc):
    """Replay HighlyAccurate's test-time image operations (PIL) on a north-up map with a
    marker at the true position (red) and one 40 px ahead of it (green); the prior is the
    output centre, heading right. Our prior, apply_offset(gt, *split_offsets_to_init(abc)),
    must see the markers where they appear."""
    Image = pytest.importorskip("PIL.Image")
    n, gamma, r = 401, 1.0, 20.0  # px, m/px, shift range in px (20 m at 1 m/px)
    c = (n - 1) / 2
    img = np.zeros((n, n, 3), np.uint8)
    ys, xs = np.mgrid[:n, :n]
    fwd = np.array([math.cos(heading), -math.sin(heading)])  # heading in image axes (v down)
    for ch, centre in ((0, np.array([c, c])), (1, np.array([c, c]) + 40 * fwd)):
        img[..., ch][(xs - centre[0]) ** 2 + (ys - centre[1]) ** 2 <= 9] = 255
    a, b, cc = abc
    sat = Image.fromarray(img)
    sat = sat.rotate(-heading / math.pi * 180)  # true heading -> image right
    gt_shift_x, gt_shift_y = -a, -b
    sat = sat.transform(
        sat.size,
        Image.AFFINE,
        (1, 0, gt_shift_x * r, 0, 1, -gt_shift_y * r),
        resample=Image.BILINEAR,
    )
    sat = sat.rotate(cc * 10.0)
    out = np.asarray(sat)
    truth_px = _blob_centre(out, 0) - c  # truth relative to the prior, image axes
    ahead_px = _blob_centre(out, 1) - c
    # ours: the prior from the truth; express the truth in the prior's body frame
    gt = MapPose(np.array([3.0, -7.0, heading]))
    prior = apply_offset(gt, *split_offsets_to_init(abc))
    rel = prior.between(gt).numpy()  # (x forward, y left, yaw)
    # the prior heads right in the output image: forward = +u, left = -v
    np.testing.assert_allclose(truth_px, [rel[0] / gamma, -rel[1] / gamma], atol=0.6)
    d = ahead_px - truth_px
    assert math.atan2(-d[1], d[0]) == pytest.approx(rel[2], abs=math.radians(1.5))

"""The KITTI readers on the real files of ../shared/data (skipped when they are absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sibcl_fg.data.kitti import KittiRawDrive, KittiSequence
from sibcl_fg.data.oxts import DataError
from sibcl_fg.geometry.pose import wrap_angle

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
RAW = SHARED / "kitti_raw"
DAY = RAW / "2011_09_26"
pytestmark = pytest.mark.skipif(
    not DAY.is_dir(), reason=f"real KITTI files not found at {DAY} (../shared/data absent)"
)


def _printed(path: Path, key: str) -> np.ndarray:
    """The numbers printed after `key:` in a KITTI calibration file, read independently."""
    for line in path.read_text().splitlines():
        if line.startswith(key + ":"):
            return np.array(line.split(":", 1)[1].split(), dtype=np.float64)
    raise AssertionError(f"{key} not in {path}")


def test_drive_calibration_reproduces_the_printed_matrices():
    drive = KittiRawDrive(RAW, "2011_09_26", 0)
    calib = drive.calib
    P = _printed(DAY / "calib_cam_to_cam.txt", "P_rect_02").reshape(3, 4)
    np.testing.assert_array_equal(calib.P_rect_02, P)
    R_rect = _printed(DAY / "calib_cam_to_cam.txt", "R_rect_00").reshape(3, 3)
    R = _printed(DAY / "calib_velo_to_cam.txt", "R").reshape(3, 3)
    T = _printed(DAY / "calib_velo_to_cam.txt", "T")
    # velodyne -> image_02 = T(K^-1 P[:, 3]) R_rect_00 [R | T]
    expect = np.eye(4)
    expect[:3, :3] = R_rect @ R
    expect[:3, 3] = R_rect @ T + np.linalg.solve(P[:, :3], P[:, 3])
    np.testing.assert_allclose(calib.T_velo2cam2, expect, atol=1e-12)
    assert calib.image_size == (1242, 375)


@pytest.mark.parametrize("root", [RAW, DAY.parent])
def test_drive_0000_has_images_and_scans_but_no_oxts(root):
    drive = KittiRawDrive(root, "2011_09_26", "0000")
    assert len(drive) == 20
    assert not drive.has_oxts
    with pytest.raises(DataError, match=r"oxts.*not found"):
        drive.oxts(0)
    img = drive.image(0)
    assert img.dtype == np.uint8 and img.shape == (375, 1242, 3)
    scan = drive.velodyne(0)
    assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 100_000


def test_real_scans_project_into_the_real_images():
    drive = KittiRawDrive(RAW, "2011_09_26", 0)
    K, T = drive.calib.K, drive.calib.T_velo2cam2
    for i in range(len(drive)):
        img = drive.image(i)
        h, w = img.shape[:2]
        p = drive.velodyne(i)[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        front = p[p[:, 2] > 0.1]
        uv = front[:, :2] / front[:, 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= -0.5)
        inside &= uv[:, 1] < h - 0.5
        depth = front[inside, 2]
        assert inside.sum() >= 10_000, f"frame {i}: {inside.sum()} points in the image"
        assert depth.min() >= 1.0 and depth.max() <= 120.0, (i, depth.min(), depth.max())
        # LiDAR returns under the image are not all at one depth: a real 3-D scene
        assert np.percentile(depth, 90) - np.percentile(depth, 10) > 5.0


def test_drive_0000_sequence_needs_timestamps():
    # the shared drive 0000 has no timestamps.txt: a sequence refuses rather than guess times
    with pytest.raises(DataError, match=r"timestamps\.txt"):
        KittiSequence(RAW, "2011_09_26", 0, require_oxts=False)
    with pytest.raises(DataError, match=r"oxts.*not found"):
        KittiSequence(RAW, "2011_09_26", 0)


def test_drive_0001_oxts_gives_a_continuous_pose_sequence():
    drive = KittiRawDrive(RAW, "2011_09_26", 1)
    assert len(drive) == 108
    oxts = drive.oxts_all()
    stamps = drive.timestamps("oxts")
    T = drive.poses()
    assert T.shape == (108, 4, 4)
    np.testing.assert_allclose(T[0, :3, 3], 0.0, atol=1e-9)
    dt = np.diff(stamps)
    assert np.all(dt > 0)
    step = np.linalg.norm(np.diff(T[:, :2, 3], axis=0), axis=1)
    speed = np.maximum(np.abs(oxts[:-1, 8]), np.abs(oxts[1:, 8]))  # vf, m/s
    assert np.all(step <= speed * dt + 0.5), np.max(step - speed * dt)
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    dyaw = np.asarray(wrap_angle(np.diff(yaw)))
    rate = np.maximum(np.abs(oxts[:-1, 22]), np.abs(oxts[1:, 22]))  # wu, rad/s
    assert np.all(np.abs(dyaw) <= rate * dt + np.radians(1.0))
    # CONVENTIONS.md: 106.97 m path, -8.27 deg heading change
    assert step.sum() == pytest.approx(106.97, abs=0.1)
    assert np.degrees(dyaw.sum()) == pytest.approx(-8.27, abs=0.1)

"""KITTI calibration and OXTS text files: real files parse, writers round-trip, clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sibcl_fg.data.calib import KittiCalib, read_kitti_calib, write_kitti_calib
from sibcl_fg.data.oxts import DataError, read_oxts_dir, read_oxts_packet, read_timestamps

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
DAY = SHARED / "kitti_raw" / "2011_09_26"
needs_shared = pytest.mark.skipif(
    not DAY.is_dir(), reason=f"real KITTI files not found at {DAY} (../shared/data absent)"
)


@needs_shared
def test_real_calibration_matches_printed_values():
    calib = read_kitti_calib(DAY)
    np.testing.assert_allclose(calib.K[0, 0], 721.5377)
    np.testing.assert_allclose(calib.K[:2, 2], [609.5593, 172.854])
    np.testing.assert_allclose(calib.t_cam0_to_cam2, [0.0598, -0.0004, 0.0027], atol=2e-4)
    # velodyne -> rectified cam0 = R_rect_00 [R|T] as printed in the files
    T_velo2cam0 = np.eye(4)
    T_velo2cam0[:3, :3] = calib.R_rect_00 @ calib.R_velo2cam0
    T_velo2cam0[:3, 3] = calib.R_rect_00 @ calib.t_velo2cam0
    np.testing.assert_allclose(calib.T_velo2cam2[:3, :3], T_velo2cam0[:3, :3])
    np.testing.assert_allclose(
        calib.T_velo2cam2[:3, 3], T_velo2cam0[:3, 3] + calib.t_cam0_to_cam2, atol=1e-12
    )
    # the defaults carried in the code are these files
    np.testing.assert_allclose(calib.T_imu2cam2, KittiCalib().T_imu2cam2, atol=1e-12)


def test_write_then_read_round_trip(tmp_path):
    calib = KittiCalib()
    write_kitti_calib(calib, tmp_path)
    back = read_kitti_calib(tmp_path)
    np.testing.assert_allclose(back.T_imu2cam2, calib.T_imu2cam2, atol=1e-6)
    np.testing.assert_allclose(back.P_rect_02, calib.P_rect_02, rtol=1e-6)
    assert back.image_size == calib.image_size


def test_malformed_calibration_names_file_and_key(tmp_path):
    write_kitti_calib(KittiCalib(), tmp_path)
    path = tmp_path / "calib_velo_to_cam.txt"
    path.write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0\n")
    with pytest.raises(DataError, match=r"calib_velo_to_cam\.txt.*'T'.*3 numbers"):
        read_kitti_calib(tmp_path)
    (tmp_path / "calib_imu_to_velo.txt").unlink()
    with pytest.raises(DataError, match="calib_imu_to_velo.txt"):
        read_kitti_calib(tmp_path)


def test_oxts_errors(tmp_path):
    (tmp_path / "data").mkdir()
    bad = tmp_path / "data" / "0000000000.txt"
    bad.write_text("1 2 3\n")
    with pytest.raises(DataError, match=r"0000000000\.txt.*30 numbers"):
        read_oxts_packet(bad)
    bad.write_text(" ".join(["1.0"] * 29 + ["x"]))
    with pytest.raises(DataError, match="0000000000.txt"):
        read_oxts_dir(tmp_path)
    with pytest.raises(DataError, match="not found"):
        read_oxts_dir(tmp_path / "nope")
    ts = tmp_path / "timestamps.txt"
    ts.write_text("2011-09-26 13:02:25.964389445\nyesterday\n")
    with pytest.raises(DataError, match=r"timestamps\.txt:2"):
        read_timestamps(ts)


@needs_shared
def test_real_timestamps_keep_nanoseconds():
    stamps = read_timestamps(DAY / "2011_09_26_drive_0001_sync" / "oxts" / "timestamps.txt")
    assert stamps.shape == (108,)
    assert np.all(np.diff(stamps) > 0.05) and np.all(np.diff(stamps) < 0.2)
    np.testing.assert_allclose(stamps[1] - stamps[0], 0.109958171, atol=1e-6)

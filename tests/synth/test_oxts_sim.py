"""Simulated OXTS packets: the KITTI text round-trips to the true pose; the motion fields agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sibcl_fg.data.oxts import read_oxts_dir
from sibcl_fg.geometry.geodesy import OXTS_FIELDS, LocalFrame, oxts_to_poses
from sibcl_fg.synth.oxts_sim import (
    GRAVITY_MPS2,
    KITTI_OXTS_DATAFORMAT,
    ImuNoise,
    drive_to_oxts,
    format_oxts_line,
    write_oxts_dir,
)

REAL_DAY = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "kitti_raw"
REAL_OXTS = REAL_DAY / "2011_09_26" / "2011_09_26_drive_0001_sync" / "oxts"
F = {n: i for i, n in enumerate(OXTS_FIELDS)}


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


class HelixDrive:
    """Analytic stand-in: a climbing circle of radius r at angular rate w, fixed roll/pitch."""

    def __init__(self, n: int = 50, r: float = 300.0, w: float = 0.04, climb: float = 0.3):
        self.name = "helix"
        self.r, self.w, self.climb = r, w, climb
        self.roll = 0.02
        self.pitch = -np.arctan2(climb, r * w)  # climbing: front up = negative pitch
        self.timestamps_s = 100.0 + 0.1 * np.arange(n)
        self.T_imu2enu = self.pose_at(self.timestamps_s)
        self.speed_mps = np.full(n, np.hypot(r * w, climb))

    def _R(self, t: float) -> np.ndarray:
        return _rz(self.w * t + np.pi / 2) @ _ry(self.pitch) @ _rx(self.roll)

    def pose_at(self, t):
        t = np.atleast_1d(np.asarray(t, float))
        T = np.tile(np.eye(4), (len(t), 1, 1))
        for i, ti in enumerate(t):
            a = self.w * ti
            T[i, :3, :3] = self._R(ti)
            T[i, :3, 3] = [self.r * np.cos(a) - self.r, self.r * np.sin(a), self.climb * ti]
        return T

    def velocity_at(self, t):
        a = self.w * np.atleast_1d(t)
        rw = self.r * self.w
        return np.stack([-rw * np.sin(a), rw * np.cos(a), np.full_like(a, self.climb)], -1)

    def acceleration_at(self, t):
        a = self.w * np.atleast_1d(t)
        k = -self.r * self.w**2
        return np.stack([k * np.cos(a), k * np.sin(a), np.zeros_like(a)], -1)

    def angular_rate_at(self, t):
        t = np.atleast_1d(t)
        return np.stack([self._R(ti).T @ [0, 0, self.w] for ti in t])


def _rot_err_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_text_round_trip_recovers_true_pose(tmp_path):
    drive = HelixDrive()
    frame = LocalFrame(49.015, 8.43, 115.0)
    oxts = drive_to_oxts(drive, frame, np.random.default_rng(0), imu_noise=ImuNoise())
    assert oxts.shape == (50, 30) and oxts.dtype == np.float64
    stamps = [f"2030-01-11 10:00:{10 + i * 0.1:012.9f}" for i in range(len(oxts))]
    write_oxts_dir(tmp_path / "oxts", oxts, stamps)
    back = np.stack([np.loadtxt(p) for p in sorted((tmp_path / "oxts" / "data").glob("*.txt"))])
    np.testing.assert_array_equal(back, read_oxts_dir(tmp_path / "oxts"))
    T = oxts_to_poses(back, frame)
    pos_err = np.linalg.norm(T[:, :3, 3] - drive.T_imu2enu[:, :3, 3], axis=1)
    assert pos_err.max() < 0.01  # 1 cm
    assert pos_err.max() < 1e-5  # and in fact far below (14 significant digits)
    assert _rot_err_deg(T[:, :3, :3], drive.T_imu2enu[:, :3, :3]).max() < 0.01
    assert (tmp_path / "oxts" / "dataformat.txt").read_text() == KITTI_OXTS_DATAFORMAT
    assert (tmp_path / "oxts" / "timestamps.txt").read_text().splitlines()[0] == stamps[0]


def test_motion_fields_follow_the_trajectory():
    drive = HelixDrive()
    oxts = drive_to_oxts(drive, LocalFrame(49.015, 8.43, 115.0), np.random.default_rng(1))
    v = drive.velocity_at(drive.timestamps_s)
    np.testing.assert_allclose(oxts[:, F["ve"]], v[:, 0], atol=1e-9)
    np.testing.assert_allclose(oxts[:, F["vn"]], v[:, 1], atol=1e-9)
    # heading frame: all horizontal speed forward, none leftward, the climb upward
    np.testing.assert_allclose(oxts[:, F["vf"]], drive.r * drive.w, atol=1e-9)
    np.testing.assert_allclose(oxts[:, F["vl"]], 0.0, atol=1e-9)
    np.testing.assert_allclose(oxts[:, F["vu"]], drive.climb, atol=1e-9)
    # specific force: gravity reaction up, centripetal r w^2 to the left (counter-clockwise)
    np.testing.assert_allclose(oxts[:, F["au"]], GRAVITY_MPS2, atol=1e-9)
    np.testing.assert_allclose(oxts[:, F["al"]], drive.r * drive.w**2, atol=1e-9)
    np.testing.assert_allclose(oxts[:, F["af"]], 0.0, atol=1e-9)
    assert np.all(oxts[:, F["az"]] > 9.7)  # body z: ~g, like the real packets (~10.2)
    np.testing.assert_allclose(oxts[:, F["wu"]], drive.w, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(oxts[:, F["wx"] : F["wz"] + 1], axis=1), drive.w)
    np.testing.assert_allclose(oxts[:, F["roll"]], drive.roll, atol=1e-12)
    np.testing.assert_allclose(oxts[:, F["pitch"]], drive.pitch, atol=1e-12)
    # status fields: RTK integer, 7-11 satellites, ~2.7 cm accuracy
    assert set(oxts[:, F["navstat"]]) == {4.0}
    assert set(oxts[:, F["posmode"]]) == {6.0}
    assert np.all((oxts[:, F["numsats"]] >= 7) & (oxts[:, F["numsats"]] <= 11))
    assert np.all((oxts[:, F["pos_accuracy"]] > 0.02) & (oxts[:, F["pos_accuracy"]] < 0.05))


def test_gps_noise_is_bounded_and_reported():
    drive = HelixDrive(n=200)
    frame = LocalFrame(49.015, 8.43, 115.0)
    oxts = drive_to_oxts(drive, frame, np.random.default_rng(2), gps_noise_m=1.0)
    err = oxts_to_poses(oxts, frame)[:, :3, 3] - drive.T_imu2enu[:, :3, 3]
    assert 0.05 < np.abs(err[:, :2]).max() < 5.0
    assert set(oxts[:, F["posmode"]]) == {4.0}
    assert np.all(oxts[:, F["pos_accuracy"]] > 1.0)
    # the error is slow (Gauss-Markov), not white: consecutive errors nearly equal
    assert np.abs(np.diff(err[:, 0])).std() < 0.2  # white noise: ~1.4


def test_line_format_matches_the_real_files():
    line = format_oxts_line(np.r_[49.015003823272, 8.4342971002335, np.zeros(23), 4, 11, 6, 6, 6])
    assert line.endswith(" 4 11 6 6 6\n")
    assert line.startswith("49.015003823272 8.4342971002335 0 0 ")
    with pytest.raises(ValueError, match="30 fields"):
        format_oxts_line(np.zeros(29))
    if REAL_OXTS.is_dir():
        assert (REAL_OXTS / "dataformat.txt").read_text() == KITTI_OXTS_DATAFORMAT
        real = np.loadtxt(REAL_OXTS / "data" / "0000000001.txt")
        text = (REAL_OXTS / "data" / "0000000001.txt").read_text().split()
        ours = format_oxts_line(real).split()
        # same number of significant digits as the real writer (to the last printed digit)
        for mine, theirs in zip(ours, text, strict=True):
            assert float(mine) == float(theirs)


def test_generated_drive_round_trip(tmp_path):
    from sibcl_fg.synth.drives import DriveConfig, generate_drives
    from sibcl_fg.synth.town import generate_town
    from sibcl_fg.synth.world import TownConfig

    cfg = TownConfig(style="rural", seed=5, size_m=80.0, margin_m=20.0)
    town = generate_town(cfg)
    drive = generate_drives(town, 1, DriveConfig(n_frames=40, seed=5))[0]
    frame = LocalFrame(cfg.origin_lat, cfg.origin_lon, cfg.origin_alt)
    oxts = drive_to_oxts(drive, frame, np.random.default_rng(0), imu_noise=ImuNoise())
    write_oxts_dir(tmp_path / "oxts", oxts, ["2030-01-01 10:00:00.000000000"] * len(oxts))
    T = oxts_to_poses(read_oxts_dir(tmp_path / "oxts"), frame)
    err = np.linalg.norm(T[:, :3, 3] - drive.T_imu2enu[:, :3, 3], axis=1)
    assert err.max() < 0.01
    assert _rot_err_deg(T[:, :3, :3], drive.T_imu2enu[:, :3, :3]).max() < 0.01
    # forward speed (heading frame) matches the drive's, the vehicle does not slide sideways
    np.testing.assert_allclose(oxts[:, F["vf"]], drive.speed_mps, atol=0.06)
    assert np.abs(oxts[:, F["vl"]]).max() < 0.1
    assert np.all(np.abs(oxts[:, F["az"]] - GRAVITY_MPS2) < 0.5)

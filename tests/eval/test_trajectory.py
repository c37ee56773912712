"""Trajectory files, alignment and drift metrics on hand-made trajectories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sibcl_fg.eval.trajectory import (
    DRIFT_COLUMNS,
    align_umeyama,
    associate,
    ate,
    compare,
    distance_travelled,
    drift_report,
    error_vs_distance,
    quat_to_rotation,
    read_kitti,
    read_trajectory,
    read_tum,
    rotation_to_quat,
    rpe,
    write_kitti,
    write_tum,
)


def _rz(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((*np.shape(yaw), 3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1] = c, -s, s, c
    R[..., 2, 2] = 1.0
    return R


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return quat_to_rotation(q)


def _poses(xyz: np.ndarray, R: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, xyz
    return T


def _drive(n: int = 201, step_m: float = 1.0) -> np.ndarray:
    """A planar drive: straight east, then a gentle left curve; heading along the path."""
    s = np.arange(n) * step_m
    yaw = np.where(s < 100.0, 0.0, (s - 100.0) / 200.0)  # curvature 1/200 m after 100 m
    # integrate the heading (midpoint rule) for positions
    dyaw = np.r_[yaw[0], 0.5 * (yaw[1:] + yaw[:-1])]
    x = np.r_[0.0, np.cumsum(step_m * np.cos(dyaw[1:]))]
    y = np.r_[0.0, np.cumsum(step_m * np.sin(dyaw[1:]))]
    return _poses(np.stack([x, y, np.zeros(n)], 1), _rz(yaw))


# --------------------------------------------------------------------------- rotations
def test_quaternion_round_trip_and_sign():
    rng = np.random.default_rng(0)
    R = np.concatenate([_random_rotations(rng, 50), _rz(np.array([np.pi, -np.pi / 2]))])
    R = np.concatenate([R, np.diag([1.0, -1.0, -1.0])[None], np.diag([-1.0, -1.0, 1.0])[None]])
    q = rotation_to_quat(R)
    assert q.shape == (len(R), 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(quat_to_rotation(q), R, atol=1e-12)
    # -q and a scaled q are the same rotation
    np.testing.assert_allclose(quat_to_rotation(-3.0 * q), R, atol=1e-12)
    # identity and a 90 deg turn about z: (0, 0, sin 45, cos 45)
    np.testing.assert_allclose(rotation_to_quat(np.eye(3)), [0, 0, 0, 1], atol=1e-15)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(rotation_to_quat(_rz(np.array(np.pi / 2))), [0, 0, s, s])


def test_zero_quaternion_rejected():
    with pytest.raises(ValueError, match="zero-norm"):
        quat_to_rotation(np.zeros(4))


# --------------------------------------------------------------------------- files
def test_kitti_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    T = _poses(rng.normal(scale=100.0, size=(7, 3)), _random_rotations(rng, 7))
    path = write_kitti(tmp_path / "a.txt", T)
    lines = path.read_text().splitlines()
    assert len(lines) == 7 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_allclose(read_kitti(path), T, atol=1e-9)
    # (N, 3, 4) input works as well; auto format detection
    write_kitti(tmp_path / "b.txt", T[:, :3, :])
    stamps, T2 = read_trajectory(tmp_path / "b.txt")
    assert stamps is None
    np.testing.assert_allclose(T2, T, atol=1e-9)


def test_tum_round_trip_with_negative_w(tmp_path):
    rng = np.random.default_rng(2)
    T = _poses(rng.normal(size=(6, 3)), _random_rotations(rng, 6))
    t = 1317000000.0 + 0.1 * np.arange(6)
    path = write_tum(tmp_path / "a.tum", t, T)
    t2, T2 = read_tum(path)
    np.testing.assert_allclose(t2, t, atol=1e-6)
    np.testing.assert_allclose(T2, T, atol=1e-9)
    # a hand-written file with a non-normalised, negative-w quaternion reads the same rotation
    q = rotation_to_quat(T[0, :3, :3])
    (tmp_path / "neg.tum").write_text(
        "# t x y z qx qy qz qw\n0.5 1 2 3 " + " ".join(str(v) for v in -2.0 * q) + "\n"
    )
    stamps, T3 = read_trajectory(tmp_path / "neg.tum")
    assert stamps.tolist() == [0.5]
    np.testing.assert_allclose(T3[0, :3, :3], T[0, :3, :3], atol=1e-12)
    np.testing.assert_allclose(T3[0, :3, 3], [1, 2, 3])


@pytest.mark.parametrize(
    ("content", "reader", "message"),
    [
        ("1 2 3\n", read_kitti, r"bad\.txt:1: expected 12"),
        (
            " ".join(["0"] * 12) + "\n\n1 2 x 4 5 6 7 8 9 10 11 12\n",
            read_kitti,
            r"bad\.txt:3: not a number: 'x'",
        ),
        (
            " ".join(["0"] * 12) + "\n" + " ".join(["0"] * 11) + "\n",
            read_kitti,
            r"bad\.txt:2: expected 12",
        ),
        ("# only a comment\n", read_kitti, r"bad\.txt: no poses"),
        ("0 1 2 3 0 0 0 0\n", read_tum, r"bad\.txt: zero quaternion"),
        ("0 1 2 nan 0 0 0 1\n", read_tum, r"bad\.txt:1: non-finite"),
        ("1 2 3 4 5\n", read_trajectory, r"bad\.txt:1: 5 columns"),
    ],
)
def test_bad_files_name_the_file_and_line(tmp_path, content, reader, message):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        reader(path)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="nope.txt"):
        read_trajectory(tmp_path / "nope.txt")


# --------------------------------------------------------------------------- association
def test_associate_nearest_one_to_one():
    t_gt = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    t_est = np.array([0.305, 0.099, 0.5, 0.101, 0.21])
    i_gt, i_est = associate(t_gt, t_est, max_dt_s=0.02)
    # 0.5 is too far; 0.099 and 0.101 tie for 0.1: one of them wins, each gt used once
    assert i_gt.tolist() == [1, 2, 3]
    assert i_est[1:].tolist() == [4, 0] and i_est[0] in (1, 3)


# --------------------------------------------------------------------------- alignment
def test_umeyama_recovers_known_transform():
    rng = np.random.default_rng(3)
    src = rng.normal(scale=10.0, size=(40, 3))
    R_true = _random_rotations(rng, 1)[0]
    t_true = np.array([5.0, -3.0, 2.0])
    dst = 1.7 * src @ R_true.T + t_true
    R, t, s = align_umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    assert s == pytest.approx(1.7)
    # rigid fit of a planar set (z = 0): still a proper rotation
    flat = src.copy()
    flat[:, 2] = 0.0
    R_z = _rz(np.array(0.4))
    R2, t2, s2 = align_umeyama(flat, flat @ R_z.T + t_true)
    assert s2 == 1.0 and np.linalg.det(R2) == pytest.approx(1.0)
    np.testing.assert_allclose(R2, R_z, atol=1e-10)
    np.testing.assert_allclose(t2, t_true, atol=1e-9)


# --------------------------------------------------------------------------- metrics
def test_distance_travelled():
    d = distance_travelled(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]]))
    np.testing.assert_allclose(d, [0.0, 5.0, 6.0])


def test_ate_of_a_known_offset():
    gt = _drive(50)[:, :3, 3]
    est = gt + np.array([0.3, -0.4, 0.0])  # 0.5 m everywhere
    m = ate(gt, est)
    for key in ("rmse_m", "mean_m", "median_m", "max_m", "p95_m"):
        assert m[key] == pytest.approx(0.5)
    # a rigid offset disappears after alignment
    assert ate(gt, est, align=True)["rmse_m"] == pytest.approx(0.0, abs=1e-9)


def test_error_vs_distance_of_linear_drift():
    gt = _drive(301)[:, :2, 3]  # 300 m
    dist = distance_travelled(gt)
    # 2 m per 100 m drift sideways (+ a constant 0.5 m offset, which is not drift)
    est = gt + np.stack([np.zeros_like(dist), 0.5 + 0.02 * dist], 1)
    r = error_vs_distance(gt, est)
    assert r["slope_m_per_100m"] == pytest.approx(2.0, rel=1e-6)
    assert r["intercept_m"] == pytest.approx(0.5, abs=1e-6)
    assert r["length_m"] == pytest.approx(300.0, rel=1e-3)
    assert r["drift_percent"] == pytest.approx(100.0 * (0.5 + 0.02 * dist[-1]) / dist[-1])
    assert [b["from_m"] for b in r["binned"]] == [0.0, 100.0, 200.0]
    medians = [b["median_m"] for b in r["binned"]]
    assert medians == pytest.approx([1.5, 3.5, 5.5], abs=0.05)
    assert r["distance_m"].shape == r["error_m"].shape == (301,)


def test_rpe_of_a_scale_error():
    gt = _drive(401)
    est = gt.copy()
    est[:, :3, 3] *= 1.01  # 1 % scale error, exact rotations
    r = rpe(gt, est, delta_m=100.0)
    assert r["t_rel_percent"] == pytest.approx(1.0, rel=0.02)
    assert r["r_rel_deg_per_100m"] == pytest.approx(0.0, abs=1e-9)
    assert r["n_segments"] > 250
    # a yaw drift of 1 deg per 100 m shows up in r_rel
    yaw_drift = np.radians(np.arange(401) * 0.01)  # 1 m per frame
    est2 = gt.copy()
    est2[:, :3, :3] = _rz(yaw_drift) @ gt[:, :3, :3]
    assert rpe(gt, est2)["r_rel_deg_per_100m"] == pytest.approx(1.0, rel=0.02)
    # too short for a segment
    assert rpe(gt[:50], est[:50])["n_segments"] == 0


# --------------------------------------------------------------------------- drift command
def test_drift_report_kitti_by_index(tmp_path):
    gt = _drive(251)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "odometry.txt", est)
    write_kitti(tmp_path / "same.txt", gt)
    result, rows = drift_report(
        tmp_path / "gt.txt", [tmp_path / "odometry.txt", tmp_path / "same.txt"]
    )
    json.dumps(result)  # JSON-serialisable
    assert [r[0] for r in rows] == ["odometry", "same"]
    assert all(len(r) == len(DRIFT_COLUMNS) for r in rows)
    odo, same = rows
    assert odo[1] == 251
    assert odo[4] == pytest.approx(1.0, rel=0.03)  # t_rel %
    assert odo[6] > 0.5  # error grows with distance
    assert same[2] == pytest.approx(0.0, abs=1e-6) and same[4] == pytest.approx(0.0, abs=1e-6)
    assert "distance_m" not in result["estimates"]["odometry"]["error_vs_distance"]


def test_drift_report_tum_by_timestamp_and_alignment(tmp_path):
    gt = _drive(201)
    t = 100.0 + 0.1 * np.arange(201)
    write_tum(tmp_path / "gt.tum", t, gt)
    # estimate: every other frame, stamps jittered by 5 ms, shifted by 2 m east
    est = gt[::2].copy()
    est[:, 0, 3] += 2.0
    write_tum(tmp_path / "est.tum", t[::2] + 0.005, est)
    result, rows = drift_report(tmp_path / "gt.tum", [tmp_path / "est.tum"])
    assert rows[0][1] == 101
    assert rows[0][2] == pytest.approx(2.0)
    aligned, rows_al = drift_report(tmp_path / "gt.tum", [tmp_path / "est.tum"], align=True)
    assert rows_al[0][2] == pytest.approx(0.0, abs=1e-6)
    assert "alignment" in aligned["estimates"]["est"]
    full = compare(tmp_path / "gt.tum", [tmp_path / "est.tum"], align=False, per_frame=True)
    assert len(full["estimates"]["est"]["error_vs_distance"]["error_m"]) == 101


def test_drift_report_length_mismatch_names_both_files(tmp_path):
    gt = _drive(20)
    write_kitti(tmp_path / "gt.txt", gt)
    write_kitti(tmp_path / "short.txt", gt[:15])
    with pytest.raises(ValueError, match=r"gt\.txt.*20.*short\.txt.*15"):
        drift_report(tmp_path / "gt.txt", [tmp_path / "short.txt"])

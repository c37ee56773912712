"""The sequential localizer end to end on the shared small synthetic world (5-frame drives):
outputs and their formats, the closed loop with a tiny random model, bad input (corrupt scans,
too short drives), the satellite feature cache and the fix calibration."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from sibcl_fg.config import ConfigError
from sibcl_fg.data.oxts import DataError
from sibcl_fg.models import ModelConfig, SIBCLModel
from sibcl_fg.runtime import available_cores
from sibcl_fg.sequential import (
    FRAMES_COLUMNS,
    TRAJECTORY_COLUMNS,
    SatFeatureCache,
    SequentialLocalizer,
    calibrate_fixes,
    load_smooth_config,
    read_frames_csv,
    smooth,
)
from sibcl_fg.solver.lm import SolverConfig

SMALL_SAMPLE = [
    "sample.image_size=[208,64]",
    "sample.n_points=300",
    "sample.sat_size_px=128",
    "sat_window_px=256",
    "sat_window_step_px=128",
    "progress=false",
]


def _drive(root: Path) -> str:
    raw = root / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    return sorted(p.name for p in (raw / date).iterdir() if p.is_dir())[0]


def _tiny_model() -> SIBCLModel:
    torch.manual_seed(0)
    cfg = ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=3))
    return SIBCLModel(cfg).eval()


def _cfg(root: Path, mode: str, *extra: str):
    return load_smooth_config(None, [*SMALL_SAMPLE, *extra], root=str(root), drive=_drive(root),
                              mode=mode)  # fmt: skip


def test_odometry_mode_writes_every_output(synth_root: Path, tmp_path: Path) -> None:
    from sibcl_fg.eval.trajectory import read_kitti, read_tum

    out = tmp_path / "odo"
    summary = smooth(_cfg(synth_root, "odometry"), out)
    n = summary["n_frames"]
    assert n == 5
    with open(out / "trajectory.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys()) == TRAJECTORY_COLUMNS
    assert len(rows) == n and all(r["fix_used"] == "0" for r in rows)
    # the first frame is the sampled prior, inside the +-10 m box of the truth (lat/lon deg)
    cols = read_frames_csv(out / "frames.csv")
    d0 = np.hypot(cols["est_east_m"][0] - cols["gt_east_m"][0],
                  cols["est_north_m"][0] - cols["gt_north_m"][0])  # fmt: skip
    assert 0.0 < d0 <= 10.0 * np.sqrt(2) + 1e-6
    T = read_kitti(out / "trajectory_kitti.txt")
    t, T2 = read_tum(out / "trajectory_tum.txt")
    assert T.shape == (n, 4, 4) and T2.shape == (n, 4, 4)
    np.testing.assert_allclose(T[:, :3, 3], T2[:, :3, 3], atol=1e-5)
    assert np.all(np.diff(t) > 0)
    s = json.loads((out / "summary.json").read_text())
    assert s["fixes"]["used"] == 0 and s["fixes"]["by_status"] == {"no_fix": n}
    assert set(s["local_frame"]) >= {"lat0", "lon0", "alt0"}
    assert (out / "config.yaml").is_file()
    # lat/lon in trajectory.csv is the estimate of the frames.csv metric pose
    from sibcl_fg.geometry.geodesy import LocalFrame

    lf = LocalFrame(s["local_frame"]["lat0"], s["local_frame"]["lon0"], s["local_frame"]["alt0"])
    en = lf.to_local(float(rows[2]["lat"]), float(rows[2]["lon"]))
    assert abs(en[0] - cols["est_east_m"][2]) < 1e-3 and abs(en[1] - cols["est_north_m"][2]) < 1e-3


def test_torch_threads_leave_a_core_to_the_odometry_process(
    synth_root: Path, tmp_path: Path
) -> None:
    cores = available_cores()
    threads = {
        (mode, *extra): SequentialLocalizer(_cfg(synth_root, mode, *extra)).torch_threads()
        for mode, *extra in [("offline",), ("offline", "odometry_process=false"), ("single",),
                             ("online", "torch_threads=3")]
    }  # fmt: skip
    assert threads == {("offline",): max(1, cores - 1), ("offline", "odometry_process=false"):
                       cores, ("single",): cores, ("online", "torch_threads=3"): 3}  # fmt: skip
    # a run sets its threads and gives the caller's back
    before = torch.get_num_threads()
    torch.set_num_threads(1 if before != 1 else 2)
    try:
        mine = torch.get_num_threads()
        smooth(_cfg(synth_root, "odometry", "torch_threads=3"), tmp_path / "t")
        assert torch.get_num_threads() == mine
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ConfigError, match="torch_threads"):
        _cfg(synth_root, "offline", "torch_threads=-1")


@pytest.mark.parametrize("mode", ["online", "offline", "single"])
def test_model_modes_run_the_closed_loop(synth_root: Path, tmp_path: Path, mode: str) -> None:
    out = tmp_path / mode
    summary = smooth(_cfg(synth_root, mode), out, model=_tiny_model())
    cols = read_frames_csv(out / "frames.csv")
    assert len(cols["frame"]) == 5
    assert set(cols["fix_status"]) <= {"used", "gate", "failed", "cov_too_large", "non_finite",
                                        "no_fix", "no_coverage"}  # fmt: skip
    assert np.isfinite(cols["est_east_m"]).all() and np.isfinite(cols["cov_ee"]).all()
    assert summary["sat_cache"]["windows_computed"] >= 1
    if mode == "single":
        # every frame starts from its own sampled prior: the priors are not a smooth path
        assert summary["metrics_prior"]["position_m"]["median"] > 1.0
    else:
        # closed loop: frame k's prior is the estimate of k-1 moved by the odometry step
        assert summary["timing_ms_per_frame"]["odometry_ms"] > 0
    if mode == "offline":
        assert "metrics_online" in summary
        assert np.isfinite(cols["online_east_m"]).all()
    assert summary["timing_ms_per_frame"]["gafe_ms"] > 0


def _world_with_corrupt_scan(synth_root: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A copy of the shared world's drive whose scan of frame 2 is cut to 1001 bytes (not a
    multiple of 16); returns the world root and that scan's path."""
    root = tmp_path / "world"
    drive = _drive(synth_root)
    date = drive.split("_drive_")[0]
    (root / "raw_data").mkdir(parents=True)
    shutil.copytree(synth_root / "raw_data" / date, root / "raw_data" / date, symlinks=True)
    scan = root / "raw_data" / date / drive / "velodyne_points" / "data" / "0000000002.bin"
    scan.write_bytes(scan.read_bytes()[:1001])
    return root, scan


def test_corrupt_scan_is_skipped_and_bridged(synth_root: Path, tmp_path: Path) -> None:
    root, scan = _world_with_corrupt_scan(synth_root, tmp_path)
    summary = smooth(_cfg(root, "odometry"), tmp_path / "out")
    assert summary["n_frames"] == 4
    assert [f["index"] for f in summary["frames_skipped"]] == [2]
    assert "0000000002.bin" in summary["frames_skipped"][0]["reason"]
    assert summary["n_bridged"] == 1
    # a missing scan right after: one gap of two frames, one bridge
    scan.with_name("0000000003.bin").unlink()
    summary = smooth(_cfg(root, "odometry"), tmp_path / "out2")
    assert summary["n_frames"] == 3 and summary["n_bridged"] == 1
    assert [f["index"] for f in summary["frames_skipped"]] == [2, 3]
    cols = read_frames_csv(tmp_path / "out2" / "frames.csv")
    assert list(cols["index"]) == [0, 1, 4] and np.isfinite(cols["est_east_m"]).all()


def test_odometry_process_gives_the_poses_of_the_serial_path(
    synth_root: Path, tmp_path: Path
) -> None:
    from sibcl_fg.sequential.odometry_ahead import DriveSelection, OdometryAhead

    # a drive with a corrupt scan: the process skips the frame the main process skips
    root, _ = _world_with_corrupt_scan(synth_root, tmp_path)
    drive = _drive(root)
    date = drive.split("_drive_")[0]
    runs = {}
    for ahead in (False, True):
        cfg = _cfg(root, "odometry", f"odometry_process={str(ahead).lower()}", "kiss.max_threads=1")
        runs[ahead] = smooth(cfg, tmp_path / f"ahead_{ahead}")
    cols = {a: read_frames_csv(tmp_path / f"ahead_{a}" / "frames.csv") for a in runs}
    for key in ("index", "est_east_m", "est_north_m", "est_yaw_deg"):
        assert np.array_equal(cols[True][key], cols[False][key]), key
    assert [f["index"] for f in runs[True]["frames_skipped"]] == [2]
    assert runs[True]["n_bridged"] == runs[False]["n_bridged"] == 1
    assert runs[True]["timing_ms_per_frame"]["odometry_process_ms"] > 0
    assert "odometry_process_ms" not in runs[False]["timing_ms_per_frame"]
    # the process's own failures reach the caller as one error, never a hang
    bad = DriveSelection(tmp_path / "nowhere", date, "0001", 0, None, 1, "none")
    with OdometryAhead(bad, _cfg(root, "odometry").kiss, np.eye(4), False) as odo:
        with pytest.raises(RuntimeError, match="odometry process failed: DataError: .*nowhere"):
            odo.pose(0)
    sel = DriveSelection(root / "raw_data", date, drive.split("_drive_")[1][:4], 0, 2, 1, "none")
    with OdometryAhead(sel, _cfg(root, "odometry").kiss, np.eye(4), False) as odo:
        assert odo.pose(0).shape == (4, 4) and odo.pose(1).shape == (4, 4)
        with pytest.raises(RuntimeError, match="frame 3 is not in its drive"):
            odo.pose(3)


def test_too_short_drive_and_bad_config(synth_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="needs >= 2"):
        smooth(_cfg(synth_root, "odometry", "stop=1"), tmp_path / "x")
    with pytest.raises(ConfigError, match="mode"):
        _cfg(synth_root, "sideways")
    with pytest.raises(ConfigError, match="sat_window_px"):
        _cfg(synth_root, "online", "sat_window_px=128")
    with pytest.raises(ConfigError, match="no_such_key"):
        _cfg(synth_root, "online", "no_such_key=1")


def test_sat_cache_crops_on_the_stride_and_reuses_windows(synth_root: Path) -> None:
    from sibcl_fg.data.satmap import XyzTileMap

    tiles = XyzTileMap(synth_root / "tiles", 18, 2)
    model = _tiny_model()
    cache = SatFeatureCache(model, tiles, 256, 128, torch.device("cpu"))
    world = json.loads((synth_root / "world.json").read_text())
    lat0 = world["config"]["towns"][0]["origin_lat"]
    lon0 = world["config"]["towns"][0]["origin_lon"]
    crop, levels = cache.crop(lat0, lon0, 128)
    assert crop.size == 128 and len(levels) == 3
    for (f, a), s in zip(levels, model.cfg.strides, strict=True):
        assert f.shape[-2:] == (128 // s, 128 // s) and a.shape[-2:] == f.shape[-2:]
    # the requested point is within one coarse stride of the crop centre
    u, v = crop.latlon_to_uv(lat0, lon0)
    assert abs(float(u) - 63.5) <= 16 and abs(float(v) - 63.5) <= 16
    # its pixels are the tiles' pixels at that place
    gx0, gy0 = cache.crop_origin(lat0, lon0, 128)
    np.testing.assert_array_equal(crop.image, tiles.read_window(gx0, gy0, 128, 128))
    # a nearby crop reuses the window's features
    crop2, _ = cache.crop(lat0 + 2e-6, lon0, 128)
    assert cache.computed == 1 and cache.hits == 1


def test_calibrate_fixes_recovers_a_known_scale(tmp_path: Path) -> None:
    from sibcl_fg.sequential.records import write_table

    rng = np.random.default_rng(0)
    n = 400
    C = np.diag([0.04, 0.09, np.radians(0.5) ** 2])
    err = rng.multivariate_normal(np.zeros(3), 4.0 * C, size=n)  # 4x the reported covariance
    rows = []
    for k in range(n):
        rows.append({
            "frame": f"{k:010d}", "gt_east_m": 0.0, "gt_north_m": 0.0, "gt_yaw_deg": 0.0,
            "fix_east_m": err[k, 0], "fix_north_m": err[k, 1],
            "fix_yaw_deg": np.degrees(err[k, 2]), "fix_status": "used",
            "fix_cov_ee": C[0, 0], "fix_cov_en": 0.0, "fix_cov_ey": 0.0,
            "fix_cov_nn": C[1, 1], "fix_cov_ny": 0.0, "fix_cov_yy": C[2, 2],
            "fix_err_lateral_m": err[k, 1], "fix_err_longitudinal_m": err[k, 0],
        })  # fmt: skip
    write_table(tmp_path / "frames.csv", FRAMES_COLUMNS, rows)
    res = calibrate_fixes([tmp_path])
    assert 3.2 < res["cov_scale"] < 4.8
    # independent errors: one frame per error
    corr = res["correlation_frames"]
    assert corr["lateral"] == pytest.approx(1.0, abs=0.3) and len(corr["runs"]) == 1
    assert corr["longitudinal"] == pytest.approx(1.0, abs=0.3)
    assert res["n_fixes"] == n
    assert 1.9 < res["nees_median_scaled"] < 2.9


def test_drift_reads_the_trajectories_smooth_writes(synth_root: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from sibcl_fg.cli import app

    out = tmp_path / "odo"
    summary = smooth(_cfg(synth_root, "odometry"), out)
    res = CliRunner().invoke(app, ["drift", "--gt", str(out / "trajectory_gt_kitti.txt"),
                                   "--est", str(out / "trajectory_kitti.txt"),
                                   "--out", str(tmp_path / "d.json")])  # fmt: skip
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "d.json").read_text())
    ate = rep["estimates"]["trajectory_kitti"]["ate"]["rmse_m"]
    # the camera-pose ATE of the files is the IMU-pose ATE of the run (same planar offsets,
    # rotated lever arm aside: within 0.5 m here)
    assert abs(ate - summary["metrics"]["ate_rmse_m"]) < 0.5
    res = CliRunner().invoke(app, ["drift", "--gt", str(out / "trajectory_gt_tum.txt"),
                                   "--est", str(out / "trajectory_tum.txt")])  # fmt: skip
    assert res.exit_code == 0 and "trajectory_tum" in res.output


def test_fix_calibration_next_to_the_checkpoint(synth_root: Path, tmp_path: Path) -> None:
    from sibcl_fg.fusion.calibration import apply_calibration, calibration_path

    ckpt = tmp_path / "model.pt"
    assert calibration_path(ckpt) == tmp_path / "model_calib.json"
    cfg = _cfg(synth_root, "online", "fusion.fix.cov_scale=2")
    fusion, info = apply_calibration(cfg.fusion, cfg.calibration, ckpt)
    assert info is None  # no file: the config's scale stays
    assert fusion.fix.cov_scale == 2
    (tmp_path / "model_calib.json").write_text(json.dumps({"cov_scale": 7.5}))
    fusion, info = apply_calibration(cfg.fusion, cfg.calibration, ckpt)
    assert info["cov_scale"] == 7.5 and fusion.fix.cov_scale == 15.0
    (tmp_path / "bad.json").write_text("{}")
    bad = _cfg(synth_root, "online", f"calibration={tmp_path / 'bad.json'}")
    with pytest.raises(ConfigError, match="bad.json"):
        apply_calibration(bad.fusion, bad.calibration, None)


def test_simulated_outliers_move_the_fixes(synth_root: Path, tmp_path: Path) -> None:
    model = _tiny_model()
    base = read_frames_csv(_run(synth_root, tmp_path / "a", model) / "frames.csv")
    out = _run(synth_root, tmp_path / "b", model, "fix_outlier_fraction=1.0")
    moved = read_frames_csv(out / "frames.csv")
    has_fix = np.isfinite(base["fix_east_m"])
    assert has_fix.any() and (moved["fix_outlier"][has_fix] == 1).all()
    d = np.hypot(
        moved["fix_east_m"] - base["fix_east_m"], moved["fix_north_m"] - base["fix_north_m"]
    )
    assert ((d[has_fix] >= 5.0 - 1e-6) & (d[has_fix] <= 30.0 + 1e-6)).all()
    s = json.loads((out / "summary.json").read_text())
    assert s["simulated_outliers"]["n"] == int(has_fix.sum())


def test_simulated_outage_has_no_fixes_and_is_reported(synth_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "gap"
    s = smooth(_cfg(synth_root, "online", "outages_s=[[0.15,0.35]]"), out, model=_tiny_model())
    cols = read_frames_csv(out / "frames.csv")
    t = cols["timestamp"] - cols["timestamp"][0]
    gap = (t >= 0.15) & (t < 0.35)
    assert gap.sum() == 2 and (cols["fix_status"][gap] == "outage").all()
    assert np.isnan(cols["fix_east_m"][gap]).all()
    (rep,) = s["outages"]
    assert rep["frames"] == 2 and rep["max_error_m"] is not None


def _run(root: Path, out: Path, model: SIBCLModel, *extra: str) -> Path:
    smooth(_cfg(root, "single", *extra), out, model=model)
    return out


def test_multi_frame_fixes_and_the_search_alternatives(synth_root: Path, tmp_path: Path) -> None:
    model = _tiny_model()
    s1 = smooth(_cfg(synth_root, "offline"), tmp_path / "k1", model=model)
    s3 = smooth(_cfg(synth_root, "offline", "fix_frames=3"), tmp_path / "k3", model=model)
    for s in (s1, s3):
        assert {"fallback_to_odometry", "n_fixes", "alternatives_used"} <= set(s["batch"])
    c1, c3 = (read_frames_csv(tmp_path / k / "frames.csv") for k in ("k1", "k3"))
    # frame 0 has no earlier frame: the same fix; later frames match more points
    assert c1["fix_east_m"][0] == pytest.approx(c3["fix_east_m"][0], abs=1e-6)
    later = np.isfinite(c1["fix_east_m"][1:]) & np.isfinite(c3["fix_east_m"][1:])
    assert later.any() and not np.allclose(c1["fix_east_m"][1:][later],
                                           c3["fix_east_m"][1:][later])  # fmt: skip
    # a fix from j frames' points has its covariance times j (frame 0: one frame; frame 1,
    # whose prior is the same in both runs, two), so the shared points count once per frame
    smooth(_cfg(synth_root, "offline", "fix_frames=3", "fix_frames_cov_inflate=false"),
           tmp_path / "k3raw", model=model)  # fmt: skip
    raw = read_frames_csv(tmp_path / "k3raw" / "frames.csv")
    assert raw["fix_east_m"][:2] == pytest.approx(c3["fix_east_m"][:2], abs=1e-6)
    for key in ("fix_cov_ee", "fix_cov_nn", "fix_cov_yy"):
        assert c3[key][0] == pytest.approx(raw[key][0], rel=1e-6)
        assert c3[key][1] == pytest.approx(2.0 * raw[key][1], rel=1e-6)
    with pytest.raises(ConfigError, match="fix_frames"):
        _cfg(synth_root, "single", "fix_frames=3")
    # each fix carries its search logit, each alternative its own (no higher: the modes
    # come strongest first), and the online choice may weigh them (hypotheses.logit_weight)
    from sibcl_fg.sequential.localizer import SequentialLocalizer

    loc = SequentialLocalizer(_cfg(synth_root, "offline", "fusion.hypotheses.logit_weight=1"),
                              model=model)  # fmt: skip
    loc.run(tmp_path / "logits")
    fixed = [r for r in loc.state.records if r.has_fix and not r.fix_failed]
    assert fixed and all(np.isfinite(r.fix_peak_logit) for r in fixed)
    with_alts = [r for r in fixed if len(r.alternatives)]
    assert with_alts
    for r in with_alts:
        assert r.alternatives_logit.shape == (len(r.alternatives),)
        assert np.all(r.alternatives_logit <= r.fix_peak_logit + 1e-9)


def test_offline_batch_weighs_the_fixes_the_online_gate_refused(
    synth_root: Path, tmp_path: Path
) -> None:
    """A gate so tight that the online pass refuses the fixes after the first: the batch
    still gets every gated fix (the online gate's choices do not bind it)."""
    over = ("fusion.fix.gate_chi2=1e-9", "fusion.fix.gate_reset_after=0",
            "fusion.fix.gate_max_sigma_m=1e4", "fusion.fix.max_sigma_m=1e4")  # fmt: skip
    s = smooth(_cfg(synth_root, "offline", *over), tmp_path / "off", model=_tiny_model())
    cols = read_frames_csv(tmp_path / "off" / "frames.csv")
    status = list(cols["fix_status"])
    n_gate, n_used = status.count("gate"), status.count("used")
    assert n_gate >= 1, status
    assert s["batch"]["n_fixes_given"] == n_gate + n_used
    assert s["batch"]["n_fixes"] <= s["batch"]["n_fixes_given"]


def test_batch_candidates_put_the_online_choice_first() -> None:
    from sibcl_fg.sequential.localizer import candidates
    from sibcl_fg.sequential.records import FrameRecord

    def rec(i: int, alts: int, hyp: int) -> FrameRecord:
        r = FrameRecord(i, str(i), float(i), np.zeros(3), np.zeros(2), 0.0)
        r.fix, r.fix_cov = np.full(3, 10.0 * i), np.eye(3)
        r.alternatives = np.arange(alts * 3, dtype=float).reshape(alts, 3) + 100 * i
        r.alternatives_cov = np.broadcast_to(2 * np.eye(3), (alts, 3, 3)).copy()
        r.hypothesis = hyp
        return r

    fix, cov, alt = candidates([rec(0, 0, 0), rec(1, 2, 2), rec(2, 1, 0)])
    assert alt is not None and alt[0].shape == (3, 2, 3)
    np.testing.assert_array_equal(fix[1], [103.0, 104.0, 105.0])  # the second alternative
    np.testing.assert_array_equal(alt[0][1, 1], [10.0, 10.0, 10.0])  # the fix took its place
    assert cov[1][0, 0] == 2.0 and alt[1][1, 1, 0, 0] == 1.0
    assert np.isnan(alt[0][0]).all() and np.isnan(alt[0][2, 1]).all()
    assert candidates([rec(0, 0, 0)])[2] is None


def test_anchor_fixes_are_the_single_frame_fixes_and_reach_the_batch(
    synth_root: Path, tmp_path: Path
) -> None:
    """anchor_every_frames=2: frames 0, 2, 4 get an anchor fix, from the frame's own coarse
    prior, blind to the loop: the very fix mode single gives that frame; the batch reports
    them."""
    from sibcl_fg.sequential.localizer import SequentialLocalizer

    model = _tiny_model()
    single = read_frames_csv(_run(synth_root, tmp_path / "single", model) / "frames.csv")
    cfg = _cfg(synth_root, "offline", "anchor_every_frames=2", "anchor_warmup_frames=0")
    loc = SequentialLocalizer(cfg, model=model)
    s = loc.run(tmp_path / "off")
    anchor = np.stack([r.anchor for r in loc.state.records])
    has = np.isfinite(anchor).all(1)
    fixed = np.isfinite(single["fix_east_m"])
    assert list(np.flatnonzero(has)) == [k for k in (0, 2, 4) if fixed[k]] and has.any()
    np.testing.assert_allclose(anchor[has, 0], single["fix_east_m"][has], atol=1e-3)
    np.testing.assert_allclose(anchor[has, 1], single["fix_north_m"][has], atol=1e-3)
    assert s["batch"]["n_anchors"] <= int(has.sum())
    assert s["batch"]["referee"] in ("off", "loop", "anchors")
    # the warm-up: every one of the first 3 frames gets an anchor, then every 4th
    cfg = _cfg(synth_root, "offline", "anchor_every_frames=4", "anchor_warmup_frames=3")
    loc = SequentialLocalizer(cfg, model=model)
    sw = loc.run(tmp_path / "warm")
    anchor = np.stack([r.anchor for r in loc.state.records])
    has = np.isfinite(anchor).all(1)
    assert list(np.flatnonzero(has)) == [k for k in (0, 1, 2, 4) if fixed[k]]
    np.testing.assert_allclose(anchor[has, :2], np.stack([single["fix_east_m"][has],
                                                          single["fix_north_m"][has]], 1),
                               atol=1e-3)  # fmt: skip
    assert sw["anchors"]["warmup_frames"] == 3
    # frames.csv carries the anchors; a table written before them reads with NaN there
    from sibcl_fg.sequential.records import write_table

    table = read_frames_csv(tmp_path / "warm" / "frames.csv")
    np.testing.assert_array_equal(np.isfinite(table["anchor_east_m"]), has)
    np.testing.assert_allclose(table["anchor_north_m"][has], anchor[has, 1], atol=1e-3)
    assert np.isfinite(table["anchor_err_lateral_m"][has]).all()
    assert (table["relocalized"] == 0).all() and np.isfinite(table["fix_hypothesis"]).all()
    old = tmp_path / "old.csv"
    write_table(old, FRAMES_COLUMNS, [{c: table[c][k] for c in FRAMES_COLUMNS}
                                      for k in range(len(has))])  # fmt: skip
    assert np.isnan(read_frames_csv(old)["anchor_east_m"]).all()
    # without anchors: none computed, no referee
    s0 = smooth(_cfg(synth_root, "offline", "anchor_every_frames=0"), tmp_path / "plain",
                model=model)  # fmt: skip
    assert s0["batch"]["n_anchors"] == 0 and s0["batch"]["referee"] == "off"
    assert "anchors" not in s0 and s["anchors"]["every_frames"] == 2


def _judging_stub(cfg: Any) -> Any:
    """A localizer with no frame done, judging anchors and first fixes under ``cfg`` (a
    :class:`SmoothConfig`); its smoother is a placeholder the judges only set to None."""
    from sibcl_fg.sequential import progress as P
    from sibcl_fg.sequential.localizer import SequentialLocalizer

    loc = SequentialLocalizer.__new__(SequentialLocalizer)
    loc.cfg = loc.run_cfg = cfg
    loc.state = P.Progress({})
    loc.smoother = "the online smoother"
    loc._probe = None
    return loc


def test_anchors_in_a_row_that_refute_the_online_estimate_restart_it() -> None:
    """The online loop locked onto a drive moved 15 deg / 7 m: the third anchor in a row that
    disagrees with it (and with the same correction as the two before) restarts the online
    smoother at that anchor; one disagreeing anchor does nothing."""
    import math

    from sibcl_fg.fusion.se2 import compose
    from sibcl_fg.fusion.simulate import curvy_path
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.records import FrameRecord

    T_gt = curvy_path(60, 0.1, speed_mps=8.0, seed=5)
    wrong = compose(np.broadcast_to([7.0, 0.0, math.radians(15.0)], T_gt.shape), T_gt)
    loc = _judging_stub(SmoothConfig(anchor_every_frames=10, anchor_probe_frames=0))
    restarted = []
    for k in range(60):
        r = FrameRecord(k, str(k), 0.1 * k, T_gt[k], np.zeros(2), 0.0)
        r.prior, r.prior_cov = wrong[k].copy(), np.diag([0.25, 0.25, 1e-4])
        if k % 10 == 0 and k > 0:
            r.anchor, r.anchor_cov = T_gt[k] + [0.2, -0.1, 0.0], np.diag([0.3, 0.3, 1e-4])
        loc._judge_anchor(r)
        if r.relocalized:
            restarted.append(k)
            # at the refuting anchors pooled: each 0.22 m off the truth the same way
            assert np.hypot(*(r.prior - T_gt[k])[:2]) < 0.3
            assert np.all(np.linalg.eigvalsh(r.prior_cov - np.diag([0.3, 0.3, 1e-4])) > -1e-9)
            # the anchors agree exactly, so the floor (anchor_restart_sigma_m 1.5 m) decides,
            # not their 3 m agreement radius
            assert np.linalg.eigvalsh(r.prior_cov[:2, :2]).min() == pytest.approx(1.5**2)
            assert loc.smoother is None
            loc.smoother = "restarted"
        loc.state.records.append(r)
    # anchors at 10, 20, 30 refute (restart at 30); after it the count starts afresh: 40, 50
    # are judged against the old (still wrong) priors of this stub, and need a third
    assert restarted == [30]
    assert np.isfinite(loc.state.records[10].anchor_m2)
    assert loc.state.records[10].anchor_m2 > loc.cfg.fusion.fix.gate_chi2
    loc.cfg = loc.run_cfg = SmoothConfig(anchor_every_frames=10, anchor_relocalize_after=0)
    r = FrameRecord(60, "60", 6.0, T_gt[-1], np.zeros(2), 0.0)
    r.prior, r.prior_cov = wrong[-1].copy(), np.diag([0.25, 0.25, 1e-4])
    r.anchor, r.anchor_cov = T_gt[-1].copy(), np.diag([0.3, 0.3, 1e-4])
    loc._judge_anchor(r)
    assert not r.relocalized and np.isfinite(r.anchor_m2)


def test_anchors_that_the_loops_own_dissent_contradicts_do_not_restart_it() -> None:
    """The anchors agree on a place 11 m east of the truth (a repetitive road) while the loop,
    4 m west of it, keeps gating (or passing over for an alternative) first fixes at the
    truth: those dissenting fixes speak against the anchors, so the loop is not restarted
    there; when the dissent points where the anchors do, the loop restarts; without the
    check it restarts at the anchors. First fixes that all agree with the loop veto the
    anchors (``anchor_consensus_veto``)."""
    import math

    from sibcl_fg.fusion.se2 import compose
    from sibcl_fg.fusion.simulate import curvy_path
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.records import FrameRecord

    T_gt = curvy_path(40, 0.1, speed_mps=8.0, seed=5)

    def moved(east_m: float) -> np.ndarray:  # the drive moved rigidly east by east_m
        return compose(np.broadcast_to([east_m, 0.0, 0.0], T_gt.shape), T_gt)

    behind, anchors = moved(-4.0), moved(11.0)

    def run(dissent_at: np.ndarray, check: bool = True, veto: float = 0.8) -> list[Any]:
        """The frames restarted at, and (frame, why) of those whose restart was refused."""
        loc = _judging_stub(SmoothConfig(anchor_every_frames=10, anchor_warmup_frames=0,
                                          anchor_dissent_check=check,
                                          anchor_consensus_veto=veto,
                                          anchor_probe_frames=0))  # fmt: skip
        restarted: list[Any] = []
        for k in range(40):
            r = FrameRecord(k, str(k), 0.1 * k, T_gt[k], np.zeros(2), 0.0)
            r.prior, r.prior_cov = behind[k].copy(), np.diag([0.04, 0.04, 1e-4])
            if k % 10 == 0 and k > 0:
                r.anchor, r.anchor_cov = anchors[k].copy(), np.diag([0.1, 0.1, 1e-4])
            loc._judge_anchor(r)
            if r.relocalized:
                assert r.restarted_by == "anchors"
                restarted.append(k)
                loc.smoother = "restarted"
            if r.restart_refused:
                restarted.append((k, r.restart_refused))
            r.est, r.est_cov = behind[k].copy(), r.prior_cov.copy()
            r.fix, r.fix_cov, r.fix_failed = dissent_at[k].copy(), np.diag([0.1, 0.1, 1e-4]), False
            # the loop gates every third first fix and uses an alternative near itself instead
            r.status, r.hypothesis = ("gate", 0) if k % 3 == 0 else ("used", 1)
            loc.state.records.append(r)
        return restarted

    assert run(T_gt) == [(30, "dissent")]  # the dissent sits at the truth, not at the anchors
    assert run(anchors) == [30]  # the dissent agrees with the anchors
    assert run(T_gt, check=False) == [30]
    assert math.isclose(SmoothConfig().anchor_relocalize_after, 3)
    # every first fix agrees with the loop (no dissent): the loop outweighs the three anchors
    # (anchor_consensus_veto), unless the veto is off
    assert run(behind) == [(30, "consensus")]
    assert run(behind, veto=0.0) == [30]
    assert run(behind, veto=1.0) == [(30, "consensus")]


class _ScoringFixer:
    """A fixer stub for probes: the fix is the prior nudged 0.1 m east, its search logit 30
    less ``slope`` per metre from the place that truly scores best (``best``, (N, 3))."""

    def __init__(self, best: np.ndarray, slope: float) -> None:
        self.best, self.slope, self.calls = best, slope, 0

    def score(self, k: int, pose: np.ndarray) -> float:
        return 30.0 - self.slope * float(np.hypot(*(pose - self.best[k])[:2]))

    def refine(self, fr: Any, rec: Any, key: str, history: bool = True) -> None:
        assert not history  # a probe is a second fix of its frame
        self.calls += 1
        rec.fix, rec.fix_cov = rec.prior + [0.1, 0.0, 0.0], np.diag([0.1, 0.1, 1e-4])
        rec.fix_failed, rec.status = False, "fix"
        rec.fix_peak_logit = self.score(rec.index, rec.prior)


def _probe_run(loop: np.ndarray, anchors: np.ndarray, best: np.ndarray, slope: float,
               stop: int | None = None, **cfg: Any) -> tuple[Any, list[Any]]:  # fmt: skip
    """The stub localizer run over ``loop`` (the online estimates) with anchors every 10
    frames at ``anchors`` and probes scored by :class:`_ScoringFixer`: (localizer, the
    frames restarted at and (frame, why) of those refused)."""
    from types import SimpleNamespace

    from sibcl_fg.fusion.se2 import between
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.records import FrameRecord

    loc = _judging_stub(SmoothConfig(**{"anchor_every_frames": 10, "anchor_warmup_frames": 0,
                                        **cfg}))  # fmt: skip
    fixer = _ScoringFixer(best, slope)
    loc.m = SimpleNamespace(fixer=fixer)
    events: list[Any] = []
    for k in range(len(loop) if stop is None else stop):
        r = FrameRecord(k, str(k), 0.1 * k, best[k], np.zeros(2), 0.0)
        r.prior, r.prior_cov = loop[k].copy(), np.diag([0.04, 0.04, 1e-4])
        r.fix, r.fix_cov, r.fix_failed = loop[k].copy(), np.diag([0.1, 0.1, 1e-4]), False
        r.fix_peak_logit, r.status = fixer.score(k, loop[k]), "used"
        if k % 10 == 0 and k > 0:
            r.anchor, r.anchor_cov = anchors[k].copy(), np.diag([0.1, 0.1, 1e-4])
        if k > 0:
            loc.state.deltas.append(between(loop[k - 1], loop[k]))
        loc._probe_fix(None, r, str(k))
        loc._judge_probe(r)
        if not r.relocalized:
            loc._judge_anchor(r)
        if r.relocalized:
            events.append(k)
            loc.smoother = "restarted"
        if r.restart_refused:
            events.append((k, r.restart_refused))
        r.est, r.est_cov = loop[k].copy(), r.prior_cov.copy()
        loc.state.records.append(r)
    return loc, events


def test_refuting_anchors_restart_the_loop_only_where_a_probe_outscores_it() -> None:
    """Anchors at 10, 20, 30 agree on a place 9 m from the loop: the next six frames each get
    a probe fix around it (moved by the odometry), searched in the loop's window, and the
    loop restarts at frame 36 at the probe's fix only when the probes outscore the loop's own
    fixes (search logits) by the margin; else the anchors are refused ("probe") and the
    count starts afresh. No probe in the warm-up or for a place inside the loop's own search
    window. A probe under way is rebuilt from the records (a resumed run)."""
    import math

    from sibcl_fg.fusion.se2 import compose
    from sibcl_fg.fusion.simulate import curvy_path
    from sibcl_fg.sequential.localizer import probe_of

    T_gt = curvy_path(70, 0.1, speed_mps=8.0, seed=5)

    def moved(east_m: float) -> np.ndarray:
        return compose(np.broadcast_to([east_m, 0.0, 0.0], T_gt.shape), T_gt)

    wrong = moved(-9.0)
    # the loop is wrong, the anchors and the probes' place right: restart at 36 near the truth
    loc, events = _probe_run(wrong, T_gt, T_gt, slope=0.5, stop=40)
    assert events == [36] and loc.m.fixer.calls == 6
    r36 = loc.state.records[36]
    assert r36.restarted_by == "anchors" and r36.probe_step == 6
    assert np.hypot(*(r36.prior - T_gt[36])[:2]) < 0.15  # the probe's fix, 0.1 m east
    assert np.linalg.eigvalsh(r36.prior_cov[:2, :2]).min() == pytest.approx(1.5**2)
    assert [r.probe_step for r in loc.state.records[29:38]] == [-1, 0, 1, 2, 3, 4, 5, 6, -1]
    # the anchors are on a neighbouring mode, the loop right: refused at 36, and the next three
    # refuting anchors (40, 50, 60) start the next probe, refused at 66
    loc, events = _probe_run(T_gt, moved(9.0), T_gt, slope=0.5)
    assert events == [(36, "probe"), (66, "probe")]
    # probes that win by less than the margin (0.3 logits a frame) restart nothing
    assert _probe_run(wrong, T_gt, T_gt, slope=0.3 / 9.0)[1] == [(36, "probe"), (66, "probe")]
    assert _probe_run(wrong, T_gt, T_gt, slope=0.3 / 9.0, anchor_probe_margin=0.2)[1][0] == 36
    # without probes the anchors restart at once (the first fixes here agree with nothing)
    assert _probe_run(wrong, T_gt, T_gt, slope=0.5, anchor_probe_frames=0,
                      anchor_consensus_veto=0.0)[1][0] == 30  # fmt: skip
    # in the warm-up, or with the anchors' place inside the loop's own search window (3 m
    # here), no probe: the restart comes at once (the consensus veto off)
    assert _probe_run(wrong, T_gt, T_gt, slope=0.5, anchor_warmup_frames=40,
                      anchor_consensus_veto=0.0)[1][0] == 30  # fmt: skip
    loc, events = _probe_run(moved(-2.5), T_gt, T_gt, slope=0.5, anchor_consensus_veto=0.0)
    assert events[0] == 30 and loc.m.fixer.calls == 0
    # nor with multi-frame fixes (the loop's searches score more points than a probe)
    loc, events = _probe_run(wrong, T_gt, T_gt, slope=0.5, fix_frames=3, anchor_consensus_veto=0.0)
    assert events[0] == 30 and loc.m.fixer.calls == 0
    # mid-probe (frame 33 done): the records give back the probe's pose and scores
    loc, _ = _probe_run(wrong, T_gt, T_gt, slope=0.5, stop=34)
    again = probe_of(loc.state.records)
    assert again is not None and loc._probe is not None
    np.testing.assert_allclose(again.pose, loc._probe.pose)
    assert again.diffs == loc._probe.diffs and len(again.diffs) == 3
    assert all(math.isclose(d, 0.5 * 9.0, abs_tol=0.2) for d in again.diffs)
    assert probe_of(loc.state.records[:30]) is None


def test_first_fixes_that_agree_against_the_loop_restart_it() -> None:
    """The loop, 4 m west of the truth, follows alternatives near itself while from frame 15
    on the search's first fixes sit at the truth: once more than twice as many of the latest
    20 frames dissent as agree with the loop (frame 28: 14 against 6), the online smoother
    restarts at them; first fixes scattered about the loop, a loop only 2 m off, or the
    restart turned off, restart nothing."""
    from sibcl_fg.fusion.se2 import compose
    from sibcl_fg.fusion.simulate import curvy_path
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.records import FrameRecord

    T_gt = curvy_path(40, 0.1, speed_mps=8.0, seed=5)
    rng = np.random.default_rng(0)

    def run(first: np.ndarray, n: int = 10, off_m: float = 4.0) -> list[tuple[int, np.ndarray]]:
        behind = compose(np.broadcast_to([-off_m, 0.0, 0.0], T_gt.shape), T_gt)
        loc = _judging_stub(SmoothConfig(anchor_every_frames=0, dissent_relocalize_after=n))
        restarted = []
        for k in range(40):
            r = FrameRecord(k, str(k), 0.1 * k, T_gt[k], np.zeros(2), 0.0)
            r.prior, r.prior_cov = behind[k].copy(), np.diag([0.04, 0.04, 1e-4])
            r.fix = (first[k] if k >= 15 else behind[k]).copy()
            r.fix_cov, r.fix_failed = np.diag([0.1, 0.1, 1e-4]), False
            loc._judge_dissent(r)
            if r.relocalized:
                assert r.restarted_by == "fixes"
                restarted.append((k, r.prior.copy()))
                loc.smoother = "restarted"
            r.est = r.prior.copy()
            loc.state.records.append(r)
        return restarted

    restarts = run(T_gt)
    # the window starts afresh after a restart; this stub's priors stay wrong, so ten more
    # dissenting frames (29-38, none agreeing) restart it again
    assert [k for k, _ in restarts] == [28, 38]
    assert np.hypot(*(restarts[0][1] - T_gt[28])[:2]) < 0.05
    scattered = T_gt + np.c_[rng.uniform(-12, 4, (40, 2)), np.zeros(40)]
    assert run(scattered) == [] and run(T_gt, n=0) == []
    # a loop 2 m off is the robust kernels' to pull back: no restart under anchor_agree_m
    assert run(T_gt, off_m=2.0) == []


def test_a_restarted_online_pass_leaves_out_the_fix_searched_around_the_refuted_estimate():
    """At a frame whose anchors refuted the online estimate, the frame's fix was searched around
    that estimate: the restarted smoother starts from the anchors alone (the frame's fix is
    not used, the batch still weighs it: ``refuted``); elsewhere the same fix is used."""
    from sibcl_fg.sequential import progress as P
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.localizer import WEIGHED_STATUSES, SequentialLocalizer
    from sibcl_fg.sequential.records import FrameRecord

    def record(relocalized: bool) -> FrameRecord:
        r = FrameRecord(5, "5", 0.5, np.zeros(3), np.zeros(2), 0.0)
        r.prior, r.prior_cov = np.array([10.0, 0.0, 0.0]), np.diag([9.0, 9.0, 0.01])
        r.fix, r.fix_cov, r.fix_failed = (
            np.array([14.0, 0.0, 0.0]),
            np.diag([0.1, 0.1, 1e-4]),
            False,
        )
        r.restarted_by = "anchors" if relocalized else ""
        return r

    for relocalized in (True, False):
        loc = SequentialLocalizer.__new__(SequentialLocalizer)
        loc.cfg = loc.run_cfg = SmoothConfig()
        loc.state = P.Progress({})
        loc.prior_cov0 = np.diag([9.0, 9.0, 0.01])
        loc.smoother = None
        r = record(relocalized)
        decision = loc._correct(r, 5)
        est, _ = loc.smoother.estimate()
        if relocalized:
            assert decision.reason == "no_fix" and not decision.used
            np.testing.assert_allclose(est, r.prior, atol=1e-9)
        else:
            assert decision.used and est[0] > 13.0
    assert "refuted" in WEIGHED_STATUSES


def _rebatch_stub(T_gt: np.ndarray, est: np.ndarray, fixes: np.ndarray, status: list[str]):
    """A localizer after len(T_gt) frames whose online estimates were ``est``, with the fixes
    ``fixes`` (status per frame) and the true odometry between the frames."""
    from sibcl_fg.fusion import OnlineSmoother
    from sibcl_fg.fusion.se2 import between
    from sibcl_fg.sequential import progress as P
    from sibcl_fg.sequential.config import SmoothConfig
    from sibcl_fg.sequential.localizer import SequentialLocalizer, prior_box_covariance
    from sibcl_fg.sequential.records import FrameRecord

    loc = SequentialLocalizer.__new__(SequentialLocalizer)
    loc.cfg = loc.run_cfg = SmoothConfig(rebatch_every_frames=10, anchor_every_frames=0)
    loc.state = P.Progress({})
    loc.prior_cov0 = prior_box_covariance(loc.cfg.sample.init)
    C_fix = np.diag([0.3**2, 0.3**2, np.radians(0.5) ** 2])
    for k in range(len(T_gt)):
        r = FrameRecord(k, str(k), 0.1 * k, T_gt[k], np.zeros(2), 0.0)
        r.prior, r.est = est[k].copy(), est[k].copy()
        r.fix, r.fix_cov, r.fix_failed, r.status = fixes[k].copy(), C_fix, False, status[k]
        loc.state.records.append(r)
        if k:
            loc.state.deltas.append(between(T_gt[k - 1], T_gt[k]))
            loc.state.dts.append(0.1)
    loc.smoother = OnlineSmoother(loc.run_cfg.fusion, est[-1], np.diag([0.04, 0.04, 1e-5]))
    loc.smoother.correct(None, None)
    return loc


def test_the_causal_batch_restarts_an_online_estimate_the_recent_fixes_refute() -> None:
    """Online locked 4 m along the road while the fixes of frames 10-39 (gated) are right:
    the batch over the 40 frames restarts it near the truth. Online right while the older
    majority of fixes is 4 m off and the recent ones agree with it: no restart."""
    from sibcl_fg.fusion.se2 import compose
    from sibcl_fg.fusion.simulate import curvy_path

    T_gt = curvy_path(40, 0.1, speed_mps=8.0, seed=3)
    off = compose(T_gt, np.broadcast_to([4.0, 0.0, 0.0], T_gt.shape))  # 4 m ahead
    fixes = np.where(np.arange(40)[:, None] < 10, off, T_gt)
    loc = _rebatch_stub(T_gt, off, fixes, ["used"] * 10 + ["gate"] * 30)
    restart = loc._rebatch()
    assert restart is not None
    pose, cov = restart
    assert np.hypot(*(pose - T_gt[-1])[:2]) < 0.5 and np.isfinite(cov).all()

    fixes = np.where(np.arange(40)[:, None] < 25, off, T_gt)
    loc = _rebatch_stub(T_gt, T_gt, fixes, ["used"] * 40)
    assert loc._rebatch() is None
    # and only every rebatch_every_frames frames
    loc = _rebatch_stub(T_gt[:39], off[:39], fixes[:39], ["gate"] * 39)
    assert loc._rebatch() is None


def test_batch_report_names_the_map_regions_by_frame():
    """summary.json's batch part lists each region the map bias found: the drive's frame
    indices (records skip frames), the median offset."""
    from types import SimpleNamespace

    from sibcl_fg.sequential.localizer import batch_report

    n = 40
    offset = np.zeros((n, 2))
    offset[10:25] = [1.9, -0.2]
    res = SimpleNamespace(
        fallback=False, n_given=n, n_fixes=n, inlier=np.ones(n, bool), rounds=0,
        hypothesis=np.zeros(n, int), referee="off", n_anchors=0, anchor_inliers=0,
        anchor_inliers_of_loop=0, map_offset=offset,
    )  # fmt: skip
    frames = [k + (3 if k >= 20 else 0) for k in range(n)]  # three frames skipped at 20
    report = batch_report(res, frames)
    assert report["map_offset_max_m"] == pytest.approx(np.hypot(1.9, 0.2))
    (region,) = report["map_regions"]
    assert region["frames"] == [10, 27]
    assert region["offset_east_m"] == pytest.approx(1.9) and region["offset_north_m"] == -0.2
    res.map_offset = np.zeros((n, 2))
    assert batch_report(res, frames)["map_regions"] == []

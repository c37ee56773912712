"""The demo end to end on a tiny drive (the shared 5-frame world, a small random model, small
images), every plot function and the report on its saved results, ``sibcl-fg plot``, and the
demo's data and output-folder rules."""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg.config import ConfigError, load_config
from sibcl_fg.data.oxts import DataError
from sibcl_fg.demo import DemoConfig, pick_frames, prepare_data, run_demo, world_matches
from sibcl_fg.eval import runs as R
from sibcl_fg.io import timestamped_dir, update_latest
from sibcl_fg.models import ModelConfig, SIBCLModel
from sibcl_fg.solver.lm import SolverConfig

PNG = b"\x89PNG\r\n\x1a\n"
DPI = 40
SMALL_SMOOTH = {
    "sample": {"image_size": [208, 64], "n_points": 300, "sat_size_px": 128},
    "sat_window_px": 256,
    "sat_window_step_px": 128,
}
METHODS = ["noisy prior", "KISS-ICP only", "single-frame SIBCL", "fused online", "fused offline"]


def _tiny_model() -> SIBCLModel:
    torch.manual_seed(0)
    return SIBCLModel(ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=3))).eval()


def _drive(root: Path) -> str:
    raw = root / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    return sorted(p.name for p in (raw / date).iterdir() if p.is_dir())[0]


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG


@pytest.fixture(scope="module")
def demo_run(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One tiny demo run (shared by the tests of this module; treat it as read-only)."""
    out = tmp_path_factory.mktemp("demo_out")
    cfg = DemoConfig(data=synth_root, drive=_drive(synth_root), frames=5, smooth=SMALL_SMOOTH,
                     frame_figures=2, plot_dpi=DPI, progress=False)  # fmt: skip
    t0 = time.perf_counter()
    summary = run_demo(cfg, out, model=_tiny_model())
    summary["test_wall_s"] = time.perf_counter() - t0
    summary["out"] = str(out)
    return summary


# --------------------------------------------------------------------------- end to end
def test_demo_writes_runs_table_plots_and_report(demo_run: dict) -> None:
    run_dir, out = Path(demo_run["run_dir"]), Path(demo_run["out"])
    # outputs/<command>/<timestamp>/ and the latest link
    assert re.fullmatch(r"\d{8}-\d{6}(-\d+)?", run_dir.name)
    assert (out / "latest").is_symlink() and os.readlink(out / "latest") == run_dir.name
    for mode in ("odometry", "single", "offline"):
        for name in ("frames.csv", "summary.json", "config.yaml", "trajectory.csv"):
            assert (run_dir / mode / name).is_file(), (mode, name)
    # the resolved demo config reads back
    cfg = load_config(DemoConfig, run_dir / "config.yaml")
    assert cfg.frames == 5 and cfg.smooth["sample"]["n_points"] == 300
    # the table: JSON, CSV, one row per method
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["kind"] == R.DEMO_KIND and summary["n_frames"] == 5
    rows = summary["table"]["rows"]
    assert [r["method"] for r in rows] == METHODS
    assert summary["table"]["columns"] == list(R.TABLE_KEYS)
    offline = json.loads((run_dir / "offline" / "summary.json").read_text())
    on, off = rows[3], rows[4]
    assert on["ate_rmse_m"] == pytest.approx(offline["metrics_online"]["ate_rmse_m"])
    assert off["ate_rmse_m"] == pytest.approx(offline["metrics"]["ate_rmse_m"])
    assert off["fixes_used"] + off["fixes_rejected"] == 5
    single = json.loads((run_dir / "single" / "summary.json").read_text())
    assert rows[0]["lateral_median_m"] == pytest.approx(
        single["metrics_prior"]["lateral_m"]["median"]
    )
    assert rows[0]["gafe_ms"] is None and rows[2]["gafe_ms"] > 0 and rows[1]["odometry_ms"] > 0
    csv_lines = (run_dir / "table.csv").read_text().splitlines()
    assert csv_lines[0].split(",") == list(R.TABLE_KEYS) and len(csv_lines) == 6
    # Table I of the single-frame run
    t1 = summary["table_i"]
    assert t1["n_frames"] == 5 and set(t1["lateral"]["recall"]) == {"0.25", "0.5", "1", "2"}
    assert set(t1["yaw"]["recall"]) == {"1", "2", "4"} and "initial" in t1
    # every plot and the report with every image embedded
    names = {Path(p).name for p in demo_run["plots"]}
    assert {"trajectories.png", "drift.png", "error_cdfs.png"} <= names
    assert len([n for n in names if n.endswith("_alignment.png")]) == 2
    assert len([n for n in names if n.endswith("_attention.png")]) == 2
    for p in demo_run["plots"]:
        assert _is_png(run_dir / p), p
    html = (run_dir / "report.html").read_text()
    assert html.count("data:image/png;base64,") == len(demo_run["plots"])
    assert "fused online" in html and "Table I" in html
    assert 'src="http' not in html and "<script" not in html


def test_plot_command_redraws_a_demo_folder_and_a_smooth_folder(demo_run: dict) -> None:
    from typer.testing import CliRunner

    from sibcl_fg.cli import app

    latest = Path(demo_run["out"]) / "latest"
    report = latest / "report.html"
    before = report.stat().st_mtime_ns
    res = CliRunner().invoke(app, ["plot", "--run", str(latest), "--dpi", str(DPI)])
    assert res.exit_code == 0, res.output
    assert "fused offline" in res.output and report.stat().st_mtime_ns >= before
    # one smooth folder: only that run's trajectory and errors
    one = Path(demo_run["run_dir"]) / "offline"
    res = CliRunner().invoke(app, ["plot", "--run", str(one), "--dpi", str(DPI)])
    assert res.exit_code == 0, res.output
    for name in ("trajectories.png", "drift.png", "error_cdfs.png"):
        assert _is_png(one / "plots" / name)
    html = (one / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "SIBCL fixes" in html


# --------------------------------------------------------------------------- plot functions
def test_tracks_of_saved_runs(demo_run: dict) -> None:
    runs = R.load_demo_runs(demo_run["run_dir"])
    assert set(runs) == {"odometry", "single", "offline"}
    tracks = R.demo_tracks(runs)
    assert [t.name for t in tracks] == ["noisy prior", "KISS-ICP only", "single-frame SIBCL",
                                        "fused online", "fused offline"]  # fmt: skip
    assert [t.dots for t in tracks] == [True, False, True, False, False]
    # the online pass of the offline run is its own causal estimate, saved in frames.csv
    np.testing.assert_allclose(
        tracks[3].east_north_m[:, 0], runs["offline"].frames["online_east_m"]
    )
    fused = tracks[-1]
    assert fused.cov_en_m2 is not None and fused.cov_en_m2.shape == (5, 2, 2)
    np.testing.assert_allclose(fused.cov_en_m2[:, 0, 1], fused.cov_en_m2[:, 1, 0])
    truth = R.truth_of(runs["offline"])
    np.testing.assert_allclose(
        fused.position_error_m, np.linalg.norm(fused.east_north_m - truth, axis=1)
    )
    # the prior's lateral error is that of frames.csv
    np.testing.assert_allclose(
        tracks[0].errors["lateral"], runs["single"].frames["prior_err_lateral_m"]
    )


def test_satellite_mosaic_is_placed_in_local_metres(demo_run: dict) -> None:
    from sibcl_fg.data.satmap import XyzTileMap
    from sibcl_fg.geometry.geodesy import LocalFrame

    run = R.load_run(Path(demo_run["run_dir"]) / "single")
    truth = R.truth_of(run)
    res = R.satellite_mosaic(run, truth, margin_m=20.0)
    assert res is not None
    img, (e0, e1, n0, n1) = res
    assert img.ndim == 3 and img.dtype == np.uint8 and img.any()
    assert e0 < truth[:, 0].min() - 19 and e1 > truth[:, 0].max() + 19
    assert n0 < truth[:, 1].min() - 19 and n1 > truth[:, 1].max() + 19
    # the mosaic pixel under a true position is the tile pixel there
    lf = run.summary["local_frame"]
    frame = LocalFrame(lf["lat0"], lf["lon0"], lf["alt0"], lf["scale"])
    cfg = run.config
    p = truth[2]
    px, py = frame.to_pixel(p, cfg["sat_zoom"], cfg["sat_scale"])
    tiles = XyzTileMap(Path(cfg["root"]) / cfg["sat_tiles"], cfg["sat_zoom"], cfg["sat_scale"])
    want = tiles.read_window(int(np.floor(px)), int(np.floor(py)), 1, 1)[0, 0]
    col = int((p[0] - e0) / (e1 - e0) * img.shape[1])
    row = int((n1 - p[1]) / (n1 - n0) * img.shape[0])
    np.testing.assert_array_equal(img[row, col], want)
    # no tiles: None
    run.config = {**cfg, "sat_tiles": "no_such_tiles"}
    assert R.satellite_mosaic(run, truth) is None


def test_each_plot_function_on_saved_results(demo_run: dict, tmp_path: Path) -> None:
    runs = R.load_demo_runs(demo_run["run_dir"])
    tracks = R.demo_tracks(runs)
    truth = R.truth_of(runs["offline"])
    mosaic = R.satellite_mosaic(runs["offline"], truth)
    paths = [
        R.plot_tracks_map(tmp_path / "map.png", truth, tracks, mosaic, title="t", dpi=DPI),
        R.plot_tracks_map(tmp_path / "map_plain.png", truth, tracks, None, dpi=DPI),
        R.plot_tracks_drift(tmp_path / "drift.png", tracks, dpi=DPI),
        R.plot_tracks_cdfs(tmp_path / "cdfs.png", tracks, dpi=DPI),
        *R.plot_runs(runs["single"], R.run_tracks(runs["single"]), tmp_path / "one", "x", DPI),
    ]
    for p in paths:
        assert _is_png(p), p
    frames = R.redraw_frame_figures(Path(demo_run["run_dir"]) / "plots", dpi=DPI)
    assert len(frames) == 4 and all(_is_png(p) for p in frames)
    rows = R.run_rows(runs["offline"])
    assert [r["method"] for r in rows] == ["SIBCL fixes", "fused online", "fused offline"]
    report = R.write_run_report(tmp_path, "t", rows, "caption", paths[:2], frames[:1])
    assert report.read_text().count("data:image/png;base64,") == 3


def test_print_rows_prints_every_method(demo_run: dict) -> None:
    from rich.console import Console

    console = Console(width=220, record=True)
    R.print_rows(demo_run["table"]["rows"], "demo", "caption", console)
    text = console.export_text()
    assert all(m in text for m in METHODS) and "n/a" in text


# --------------------------------------------------------------------------- data and outputs
def _fake_world(root: Path, **command) -> None:
    from sibcl_fg.synth.export import EXPORT_VERSION
    from sibcl_fg.synth.world import GENERATOR_VERSION

    cmd = {"style": "suburb", "seed": 301, "drives": 1, "frames": 300, "size_m": 400.0,
           "test_style": None, "margin_m": None, **command}  # fmt: skip
    doc = {
        "generator_version": GENERATOR_VERSION,
        "export_version": EXPORT_VERSION,
        "config": {"command": cmd},
        "towns": [{"role": "main", "drives": [{"folder": "2030_01_16_drive_0001_sync"}]}],
    }
    root.mkdir(parents=True, exist_ok=True)
    (root / "world.json").write_text(json.dumps(doc))


def test_world_matches_and_prepare_data(tmp_path: Path) -> None:
    cfg = DemoConfig(data=tmp_path / "w")
    _fake_world(tmp_path / "w")
    assert world_matches(tmp_path / "w", cfg)
    _, drive, info = prepare_data(cfg)  # reused, not regenerated
    assert drive == "2030_01_16_drive_0001_sync" and info["world"] == "reused"
    assert world_matches(tmp_path / "w", DemoConfig(frames=100))  # fewer frames of it
    assert not world_matches(tmp_path / "w", DemoConfig(frames=301))
    assert not world_matches(tmp_path / "w", DemoConfig(seed=302))
    assert not world_matches(tmp_path / "missing", cfg)
    # a folder that is not a synthetic world is never replaced
    (tmp_path / "real").mkdir()
    (tmp_path / "real" / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match="not a synthetic world"):
        prepare_data(DemoConfig(data=tmp_path / "real"))
    with pytest.raises(DataError, match="not found"):
        prepare_data(DemoConfig(data=tmp_path / "real", drive="2030_01_16_drive_0009_sync"))


def test_demo_config_checks() -> None:
    with pytest.raises(ConfigError, match="frames"):
        DemoConfig(frames=1)
    with pytest.raises(ConfigError, match="smooth.mode"):
        DemoConfig(smooth={"mode": "online"})
    # the default world folder follows the town
    assert DemoConfig().data == Path("data/demo/suburb_301")
    assert load_config(DemoConfig, None, ["seed=302"]).data == Path("data/demo/suburb_302")
    assert pick_frames([f"{i:010d}" for i in range(300)], 3) == ["0000000050", "0000000150",
                                                                  "0000000250"]  # fmt: skip
    assert pick_frames(["a", "b"], 3) == ["a", "b"] and pick_frames(["a"], 0) == []


def test_timestamped_dirs_and_latest_link(tmp_path: Path) -> None:
    a = timestamped_dir(tmp_path, "20300101-100000")
    b = timestamped_dir(tmp_path, "20300101-100000")
    assert a.name == "20300101-100000" and b.name == "20300101-100000-1"
    assert update_latest(tmp_path, a) == tmp_path / "latest"
    assert os.readlink(tmp_path / "latest") == a.name
    update_latest(tmp_path, b)
    assert os.readlink(tmp_path / "latest") == b.name and (tmp_path / "latest").resolve() == b
    assert not list(tmp_path.glob(".latest*"))
    # a real folder named latest is left alone
    other = tmp_path / "x"
    (other / "latest").mkdir(parents=True)
    assert update_latest(other, a) is None and (other / "latest").is_dir()

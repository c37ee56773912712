"""Each figure writes a decodable, non-blank PNG (tiny inputs, low dpi)."""

from __future__ import annotations

import numpy as np
import pytest

from sibcl_fg.eval.plots import (
    plot_attention,
    plot_error_cdfs,
    plot_error_vs_distance,
    plot_frame_alignment,
    plot_trajectories,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
DPI = 40


def _check_png(path) -> np.ndarray:
    import matplotlib.image as mpimg

    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 50 and img.shape[1] > 50
    assert float(np.var(img[..., :3])) > 1e-4  # not blank
    return img


def _track(n: int = 40) -> np.ndarray:
    s = np.linspace(0.0, 60.0, n)
    return np.stack([s, 5.0 * np.sin(s / 15.0)], 1)


def test_plot_trajectories_with_mosaic_and_ellipses(tmp_path):
    rng = np.random.default_rng(0)
    truth = _track()
    est = truth + rng.normal(scale=0.5, size=truth.shape)
    cov = np.tile(np.diag([1.0, 0.25]), (len(est), 1, 1))
    cov[3] = np.nan  # non-finite covariances are skipped
    mosaic = rng.integers(0, 255, size=(32, 48, 3), dtype=np.uint8)
    path = plot_trajectories(
        tmp_path / "sub" / "traj.png",
        {"truth": truth, "fused": est, "odometry": truth * 1.02},
        mosaic=mosaic,
        mosaic_extent_m=(-20.0, 80.0, -30.0, 30.0),
        ellipses={"fused": cov},
        ellipse_every=5,
        title="drive 0",
        dpi=DPI,
    )
    assert path == tmp_path / "sub" / "traj.png"
    _check_png(path)
    # without a mosaic
    _check_png(plot_trajectories(tmp_path / "plain.png", {"gt": truth}, dpi=DPI))
    # per-frame values as dots
    dots = {"truth": truth, "prior": truth + rng.normal(scale=3.0, size=truth.shape)}
    _check_png(plot_trajectories(tmp_path / "dots.png", dots, markers=["prior"], dpi=DPI))


def test_plot_trajectories_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="mosaic_extent_m"):
        plot_trajectories(tmp_path / "x.png", {"a": _track()}, mosaic=np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="ellipses"):
        plot_trajectories(tmp_path / "x.png", {"a": _track()}, ellipses={"b": np.eye(2)[None]})
    assert not (tmp_path / "x.png").exists()


def test_plot_error_vs_distance(tmp_path):
    d = np.linspace(0.0, 500.0, 30)
    errors = {"odometry": 0.02 * d, "fused": 0.3 + 0.001 * d, "own": (d[:10], d[:10] * 0.01)}
    _check_png(plot_error_vs_distance(tmp_path / "evd.png", d, errors, title="drift", dpi=DPI))
    _check_png(plot_error_vs_distance(tmp_path / "evd_log.png", d, errors, log_y=True, dpi=DPI))


def test_plot_error_cdfs(tmp_path):
    rng = np.random.default_rng(1)
    errors = {
        "SIBCL": {
            "lateral": rng.normal(0, 0.3, 50),
            "longitudinal": rng.normal(0, 1.0, 50),
            "yaw": rng.normal(0, 1.0, 50),
        },
        "initial": {
            "lateral": rng.uniform(-10, 10, 50),
            "longitudinal": rng.uniform(-10, 10, 50),
            "yaw_deg": np.r_[rng.uniform(-30, 30, 49), np.nan],
        },
    }
    _check_png(plot_error_cdfs(tmp_path / "cdf.png", errors, dpi=DPI))


def test_plot_frame_alignment(tmp_path):
    rng = np.random.default_rng(2)
    sat = rng.integers(0, 255, size=(64, 64, 3), dtype=np.uint8)
    base = rng.uniform(10, 54, size=(200, 2))
    uv = {"initial": base + 5.0, "true": base, "estimated": base + 0.5}
    vehicle = {
        "initial": np.array([37.0, 37.0]),
        "true": np.array([32.0, 32.0]),
        "estimated": np.array([32.5, 32.5]),
    }
    iterates = np.linspace([37.0, 37.0], [32.5, 32.5], 6)
    path = plot_frame_alignment(
        tmp_path / "align.png",
        sat,
        uv,
        vehicle,
        iterates_uv=iterates,
        title="frame 3",
        vehicle_yaw_rad={"true": 0.3, "estimated": 0.35},
        dpi=DPI,
    )
    _check_png(path)


def test_plot_attention(tmp_path):
    rng = np.random.default_rng(3)
    ground = rng.integers(0, 255, size=(32, 96, 3), dtype=np.uint8)
    sat = rng.integers(0, 255, size=(48, 48, 3), dtype=np.uint8)
    path = plot_attention(
        tmp_path / "att.png", ground, rng.random((8, 24)), sat, np.ones((12, 12)), dpi=DPI
    )
    _check_png(path)

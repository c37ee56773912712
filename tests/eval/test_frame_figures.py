"""The per-frame figures (paper Fig. 3, 4/5) of a small random model on a frame of the shared
synthetic world: the data they show, the saved ``.npz`` and the redraw from it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg.eval.frame_figures import (
    POSE_NAMES,
    draw_frame_figures,
    frame_figure_data,
    frame_figures,
    load_frame_data,
)
from sibcl_fg.models import ModelConfig, SIBCLModel
from sibcl_fg.solver.lm import SolverConfig

PNG = b"\x89PNG\r\n\x1a\n"
SAT_PX = 120  # not a multiple of the coarsest stride: the model pads the crop


@pytest.fixture(scope="module")
def model() -> SIBCLModel:
    torch.manual_seed(0)
    return SIBCLModel(ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=3))).eval()


@pytest.fixture(scope="module")
def sample(synth_root: Path, tmp_path_factory: pytest.TempPathFactory):
    from sibcl_fg.data.registry import make_dataset

    key = (synth_root / "train_files.txt").read_text().split()[2]
    split = tmp_path_factory.mktemp("ff") / "split.txt"
    split.write_text(key + "\n")
    ds = make_dataset("kitti", {
        "root": str(synth_root), "split": str(split), "layout": "patches",
        "use_split_offsets": False,
        "sample": {"image_size": [208, 64], "n_points": 300, "sat_size_px": SAT_PX},
    })  # fmt: skip
    return ds[0]


def test_frame_figure_data(model: SIBCLModel, sample) -> None:
    d = frame_figure_data(model, sample)
    n_valid = int(sample.points_mask.sum())
    for name in POSE_NAMES:
        assert d[f"uv_{name}"].shape == (n_valid, 2)
    assert d["sat_image"].shape == (SAT_PX, SAT_PX, 3) and d["sat_image"].dtype == np.uint8
    assert d["ground_image"].shape == (64, 208, 3)
    # the crop is centred on the GPS position: the true vehicle is at its centre pixel
    c = (SAT_PX - 1) / 2.0
    np.testing.assert_allclose(d["vehicle_uv"][1], [c, c], atol=1.0)
    # iterates start at the initial pose and end at the estimate
    np.testing.assert_allclose(d["iterates_uv"][0], d["vehicle_uv"][0], atol=1e-6)
    np.testing.assert_allclose(d["iterates_uv"][-1], d["vehicle_uv"][2], atol=1e-3)
    # attention per level, cropped to the (padded) crop: ceil(120 / 16) = 8
    assert list(d["strides"]) == [16, 4, 1]
    assert d["sat_attention_0"].shape == (8, 8) and d["sat_attention_2"].shape == (SAT_PX, SAT_PX)
    assert d["grd_attention_2"].shape == (64, 208)
    assert d["errors"].shape == (2, 3) and np.isfinite(d["errors"]).all()
    assert str(d["key"]).endswith(".png")


def test_frame_figures_write_pngs_and_npz_and_redraw(
    model: SIBCLModel, sample, tmp_path: Path
) -> None:
    paths = frame_figures(model, sample, tmp_path, "frame_x", dpi=40)
    assert [p.name for p in paths] == ["frame_x_alignment.png", "frame_x_attention.png"]
    for p in paths:
        assert p.read_bytes()[:8] == PNG
    data = load_frame_data(tmp_path / "frame_x.npz")
    again = draw_frame_figures(data, tmp_path / "redraw", "f", attention_level=0, dpi=40)
    assert all(p.read_bytes()[:8] == PNG for p in again)
    with pytest.raises(ValueError, match="attention level"):
        draw_frame_figures(data, tmp_path, "f", attention_level=3)

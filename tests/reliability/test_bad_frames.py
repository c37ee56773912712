"""One bad frame does not cost a drive: a corrupt image in ``smooth`` is skipped and counted
like a corrupt scan, and the drive goes on."""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from sibcl_fg.models import ModelConfig, SIBCLModel
from sibcl_fg.sequential import load_smooth_config, read_frames_csv, smooth
from sibcl_fg.solver.lm import SolverConfig

SMALL = ["sample.image_size=[208,64]", "sample.n_points=300", "sample.sat_size_px=128",
         "sat_window_px=256", "sat_window_step_px=128", "progress=false",
         "calibration="]  # fmt: skip


def _drive(root: Path) -> str:
    raw = root / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    return sorted(p.name for p in (raw / date).iterdir() if p.is_dir())[0]


def test_corrupt_image_is_skipped_like_a_corrupt_scan(synth_root: Path, tmp_path: Path) -> None:
    drive = _drive(synth_root)
    date = drive.split("_drive_")[0]
    root = tmp_path / "world"
    (root / "raw_data").mkdir(parents=True)
    shutil.copytree(synth_root / "raw_data" / date, root / "raw_data" / date, symlinks=True)
    image = root / "raw_data" / date / drive / "image_02" / "data" / "0000000002.png"
    data = image.read_bytes()
    # the PNG header stays valid (the cheap check passes); the pixels cannot be decoded
    image.write_bytes(data[:60])
    torch.manual_seed(0)
    model = SIBCLModel(ModelConfig(channels=(16, 16, 8), solver=SolverConfig(iterations=2)))
    cfg = load_smooth_config(None, [*SMALL, f"sat_tiles={synth_root / 'tiles'}"],
                             root=str(root), drive=drive, mode="single")  # fmt: skip
    summary = smooth(cfg, tmp_path / "out", model=model.eval())
    assert summary["n_frames"] == 4
    assert [f["index"] for f in summary["frames_skipped"]] == [2]
    assert "0000000002.png" in summary["frames_skipped"][0]["reason"]
    assert list(read_frames_csv(tmp_path / "out" / "frames.csv")["index"]) == [0, 1, 3, 4]

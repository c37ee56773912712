"""A scan with NaN or inf points is refused by the scan reader itself, so that every command
gets the check: ``evaluate`` and ``train`` (the KITTI-CVL dataset) refuse the frame naming
the scan, ``smooth`` (the sequence) skips it like any broken frame."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from sibcl_fg.data.build import SampleConfig
from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset, KittiSequence, read_velodyne
from sibcl_fg.errors import DataError


def _scan(path: Path, bad: float | None = None) -> Path:
    pts = np.arange(40, dtype="<f4").reshape(10, 4)
    if bad is not None:
        pts[3, 1] = bad
        pts[7, 0] = bad
    pts.tofile(path)
    return path


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_reader_refuses_non_finite_points(tmp_path: Path, bad: float) -> None:
    path = _scan(tmp_path / "0000000000.bin", bad)
    with pytest.raises(DataError) as err:
        read_velodyne(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}: non-finite coordinates in the scan")
    assert "2 of 10 points" in msg and "point 3" in msg and "\n" not in msg


def test_reader_keeps_a_non_finite_reflectance(tmp_path: Path) -> None:
    path = _scan(tmp_path / "0000000000.bin")
    data = np.fromfile(path, "<f4").reshape(-1, 4)
    data[2, 3] = np.nan  # reflectance only: the geometry is fine
    data.tofile(path)
    assert read_velodyne(path).shape == (10, 4)


def _clone(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, copy_function=__import__("os").link)
    return dst


def _first_test_frame(root: Path) -> tuple[str, str, str]:
    line = (root / "test1_files.txt").read_text().splitlines()[0]
    date, drive, frame = line.split()[0].split("/")
    return date, drive, Path(frame).stem


def test_dataset_and_sequence_get_the_check(synth_root: Path, tmp_path: Path) -> None:
    root = _clone(synth_root, tmp_path / "world")
    date, drive, frame = _first_test_frame(root)
    scan = root / "raw_data" / date / drive / "velodyne_points" / "data" / f"{frame}.bin"
    pts = np.fromfile(scan, "<f4").reshape(-1, 4)
    pts[5, 2] = np.nan
    scan.unlink()  # a new file: the hard link to the shared world stays intact
    pts.tofile(scan)
    sample = SampleConfig(image_size=(96, 32), n_points=32, sat_size_px=64)
    ds = KittiCVLDataset(KittiCVLConfig(root=root, split="test1", layout="tiles", sample=sample))
    with pytest.raises(DataError, match=rf"^{scan}: non-finite coordinates"):
        ds[0]
    seq = KittiSequence(root, date, drive, stop=2)
    assert [f.index for f in seq] == [1]
    assert seq.skipped[0][0] == 0 and str(scan) in seq.skipped[0][1]

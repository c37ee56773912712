"""scripts/region_error.py: the fused error inside and outside a range of frames."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.eval.frames_csv import FRAMES_COLUMNS

REPO = Path(__file__).resolve().parents[2]


def _frames_csv(folder: Path, err_east: np.ndarray) -> None:
    folder.mkdir(parents=True)
    with open(folder / "frames.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, FRAMES_COLUMNS)
        w.writeheader()
        for i, e in enumerate(err_east):
            row = dict.fromkeys(FRAMES_COLUMNS, "0")
            row.update(frame=f"{i:010d}", fix_status="used", index=str(i),
                       gt_east_m=str(10.0 + i), est_east_m=str(10.0 + i + e),
                       online_east_m=str(10.0 + i + 2 * e))  # fmt: skip
            w.writerow(row)


def test_errors_inside_and_outside_the_frames(tmp_path: Path) -> None:
    err = np.r_[np.full(5, 0.1), np.full(10, 2.0), np.full(5, 0.3)]  # frames 5-14 off by 2 m
    _frames_csv(tmp_path / "run", err)
    script = REPO / "scripts" / "region_error.py"
    res = subprocess.run([sys.executable, str(script), str(tmp_path / "run"), "--frames", "5:14"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    doc = json.loads(res.stdout)[str(tmp_path / "run")]
    assert doc["est"]["inside_median_m"] == 2.0 and doc["est"]["n_inside"] == 10
    assert abs(doc["est"]["outside_median_m"] - 0.2) < 1e-9
    assert doc["online"]["inside_median_m"] == 4.0
    bad = subprocess.run([sys.executable, str(script), str(tmp_path / "run"), "--frames", "9:3"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode != 0 and "FIRST (9) must be <= LAST (3)" in bad.stderr
    assert "Traceback" not in bad.stderr

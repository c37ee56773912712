"""scripts/compare_checkpoints.py: paired differences of two evaluations with intervals."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

COLUMNS = ("frame_id", "init_lateral_m", "lateral_m", "longitudinal_m", "yaw_deg")


def _write(folder: Path, lat: np.ndarray, lon: np.ndarray, names: list[str]) -> Path:
    folder.mkdir(parents=True)
    with open(folder / "per_frame.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, COLUMNS)
        w.writeheader()
        for k, (a, b) in enumerate(zip(lat, lon, strict=True)):
            w.writerow({"frame_id": names[k], "init_lateral_m": 1.5, "lateral_m": a,
                        "longitudinal_m": b, "yaw_deg": 0.5})  # fmt: skip
    return folder


def test_paired_difference_and_lost_share(tmp_path: Path, run_script) -> None:
    rng = np.random.default_rng(1)
    n = 200
    names = [f"d/f{k:04d}.png" for k in range(n)]
    lat, lon = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    lon_b = lon.copy()
    lon_b[:20] = 50.0  # B loses 10 % of the frames; lateral 0.5 m worse everywhere
    a = _write(tmp_path / "a", lat, lon, names)
    b = _write(tmp_path / "b", lat + 0.5, lon_b, names)
    res = run_script("compare_checkpoints.py", a, b)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["n_frames"] == n and out["A"]["lost_pct"] == 0 and out["B"]["lost_pct"] == 10
    d = out["difference"]
    assert abs(d["lateral_m"]["B_minus_A"] - 0.5) < 1e-9
    lo, hi = d["lateral_m"]["ci95"]
    assert lo <= 0.5 <= hi and lo > 0.4
    assert d["lost"]["ci95"][0] > 0  # 10 points more lost, the interval excludes 0
    assert d["yaw_deg"]["B_minus_A"] == 0


def test_other_frames_are_refused(tmp_path: Path, run_script) -> None:
    a = _write(tmp_path / "a", np.zeros(3), np.zeros(3), ["x", "y", "z"])
    b = _write(tmp_path / "b", np.zeros(3), np.zeros(3), ["x", "y", "w"])
    res = run_script("compare_checkpoints.py", a, b)
    assert res.returncode != 0 and "not the same frames and priors" in res.stderr
    assert "Traceback" not in res.stderr
    res = run_script("compare_checkpoints.py", a)
    assert res.returncode != 0 and "odd number" in res.stderr

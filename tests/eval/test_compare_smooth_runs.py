"""scripts/compare_smooth_runs.py: paired block-bootstrap comparison of sequential runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sibcl_fg.eval.frames_csv import FRAMES_COLUMNS
from sibcl_fg.io import write_csv


def _run_dir(folder: Path, offline_m: np.ndarray, online_m: np.ndarray) -> Path:
    """A run folder whose frames.csv has these errors, all along the road."""
    rows = []
    for k, (e_off, e_on) in enumerate(zip(offline_m, online_m, strict=True)):
        row = dict.fromkeys(FRAMES_COLUMNS, 0.0)
        row.update(frame=f"{k:010d}", index=k, fix_status="used", err_longitudinal_m=e_off,
                   online_err_longitudinal_m=e_on)  # fmt: skip
        rows.append([row[c] for c in FRAMES_COLUMNS])
    write_csv(folder / "frames.csv", FRAMES_COLUMNS, rows)
    return folder


def test_a_lost_online_stretch_shows_in_p95_and_share_over_1m(tmp_path: Path, run_script) -> None:
    rng = np.random.default_rng(0)
    n = 300
    off = rng.uniform(0.1, 0.3, n)
    on_a = off + 0.05
    on_a[60:120] = 12.0  # A's online pass is lost for 60 frames, B's is not
    a = _run_dir(tmp_path / "a", off, on_a)
    b = _run_dir(tmp_path / "b", off, off + 0.05)
    res = run_script("compare_smooth_runs.py", "--a", str(a), "--b", str(b), "--n-boot", "300")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["online"]["n_frames"] == 300
    over = out["online"]["share_over_1m"]
    assert abs(over["a"] - 0.2) < 1e-9 and over["b"] == 0.0
    # two lost blocks of ten: a resample may miss both, so the interval reaches 0
    assert over["ci95"][0] < -0.05 and over["ci95"][1] <= 0.0
    p95 = out["online"]["p95_m"]
    assert p95["a"] > 11.0 and p95["b"] < 0.4
    assert out["offline"]["median_m"]["b_minus_a"] == 0.0
    assert out["offline"]["median_m"]["ci95"] == [0.0, 0.0]


def test_runs_that_do_not_pair_up_are_refused(tmp_path: Path, run_script) -> None:
    a = _run_dir(tmp_path / "a", np.zeros(40), np.zeros(40))
    b = _run_dir(tmp_path / "b", np.zeros(30), np.zeros(30))
    res = run_script("compare_smooth_runs.py", "--a", str(a), "--b", str(b))
    assert res.returncode != 0 and "not the same drive" in res.stderr
    res = run_script("compare_smooth_runs.py", "--a", str(a), str(a), "--b", str(b))
    assert res.returncode != 0 and "must pair up" in res.stderr


def test_a_folder_without_a_readable_frames_csv_is_named(tmp_path: Path, run_script) -> None:
    a = _run_dir(tmp_path / "a", np.zeros(30), np.zeros(30))
    res = run_script("compare_smooth_runs.py", "--a", a, "--b", tmp_path / "missing")
    assert res.returncode != 0 and "missing/frames.csv: no such file" in res.stderr
    assert "Traceback" not in res.stderr
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "frames.csv").write_text("frame,index\n0,0\n")
    res = run_script("compare_smooth_runs.py", "--a", a, "--b", tmp_path / "bad")
    assert res.returncode != 0 and "bad/frames.csv" in res.stderr
    assert "Traceback" not in res.stderr

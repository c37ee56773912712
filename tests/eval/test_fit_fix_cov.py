"""scripts/fit_fix_cov.py: the covariance factor fitted on validation runs, reported on others;
a run without the search's columns is refused in one line."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from sibcl_fg.eval.per_frame import CSV_COLUMNS


def _write(folder: Path, rng: np.random.Generator, n: int, columns=CSV_COLUMNS) -> Path:
    """A run whose errors have covariance diag(0.04, 0.04, 1e-4) * exp(-1 - logit(mass))."""
    folder.mkdir(parents=True)
    mass = rng.uniform(0.05, 0.9, n)
    f = np.exp(-1.0 - np.log(mass / (1 - mass)))
    e = rng.standard_normal((n, 3)) * np.sqrt(np.array([0.04, 0.04, 1e-4]) * f[:, None])
    with open(folder / "per_frame.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, columns, extrasaction="ignore")
        w.writeheader()
        for k in range(n):
            w.writerow({c: 0 for c in columns} | {
                "frame_id": f"d/f{k:04d}.png", "east_m": e[k, 0], "north_m": e[k, 1],
                "yaw_deg": np.degrees(e[k, 2]), "cov_ee": 0.04, "cov_nn": 0.04,
                "cov_yy": 1e-4, "quality": 0.5, "peak_mass": mass[k], "cost_mean": 0.01,
            })  # fmt: skip
    return folder


def test_fit_on_validation_runs_and_report_on_others(tmp_path: Path, run_script) -> None:
    rng = np.random.default_rng(3)
    val = _write(tmp_path / "val", rng, 800)
    held = _write(tmp_path / "held", rng, 400)
    res = run_script("fit_fix_cov.py", val, "--report", held, "--out", tmp_path / "fit.json")
    assert res.returncode == 0, res.stderr
    out = json.loads((tmp_path / "fit.json").read_text())
    assert abs(out["cov_coef"][1] + 1.0) < 0.15  # the drawn dependence on the mass
    runs = out["runs"]
    assert runs[str(val)]["role"] == "fit" and runs[str(held)]["role"] == "report"
    # the LM's constant covariance does not rank the fixes; the fitted one does
    assert runs[str(held)]["lm"]["auc_sigma"] == 0.5
    assert runs[str(held)]["fitted"]["auc_sigma"] > 0.6
    assert abs(runs[str(held)]["fitted"]["nees_median"] - 2.37) < 0.6


def test_a_run_without_the_search_columns_is_refused(tmp_path: Path, run_script) -> None:
    cols = tuple(c for c in CSV_COLUMNS if c not in ("peak_mass", "cost_mean"))
    run = _write(tmp_path / "lm", np.random.default_rng(0), 20, cols)
    res = run_script("fit_fix_cov.py", run)
    assert res.returncode != 0 and "Traceback" not in res.stderr
    assert "peak_mass" in res.stderr and "search-mode runs" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1

"""Single- vs multi-frame satellite fixes along a drive: accuracy and cost of fix_frames K.

For each drive and each K, runs ``sibcl-fg smooth`` (mode offline, the bundled model unless
``--checkpoint``) with ``fix_frames=K`` and reports, from its frames.csv and summary.json, the
fixes' lateral / longitudinal / yaw errors against the truth (median, with a 95 % bootstrap
interval, over the frames with a fix), the fraction of frames whose fix is within 1 m, the
fused offline position error, and ms per frame of the model. Prints JSON.

    .venv/bin/python scripts/bench_multiframe.py data/val/suburb_201 data/val/rural_203 \\
        --frames 120 --k 1 5 10 --out outputs/bench_multiframe
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.eval.metrics import bootstrap_ci
from sibcl_fg.sequential import read_frames_csv


def _drive(world: Path) -> str:
    raw = world / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    return sorted(p.name for p in (raw / date).iterdir() if p.is_dir() and "_drive_" in p.name)[0]


def _median(values: np.ndarray) -> dict[str, float]:
    v = np.abs(values[np.isfinite(values)])
    if len(v) == 0:
        return {"median": float("nan"), "ci95": [float("nan")] * 2, "n": 0}
    lo, hi = bootstrap_ci(v, np.median)
    ci = [float("nan") if x is None else float(x) for x in (lo, hi)]
    return {"median": float(np.median(v)), "ci95": ci, "n": int(len(v))}


def run(world: Path, k: int, frames: int, out: Path, checkpoint: str | None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "sibcl_fg.cli", "smooth", "--data", str(world), "--drive",
           _drive(world), "--mode", "offline", "--out", str(out), f"fix_frames={k}",
           f"stop={frames}", "progress=false"]  # fmt: skip
    if checkpoint:
        cmd += ["--checkpoint", checkpoint]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    cols = read_frames_csv(out / "frames.csv")
    summary = json.loads((out / "summary.json").read_text())
    lat, lon = cols["fix_err_lateral_m"], cols["fix_err_longitudinal_m"]
    pos = np.hypot(lat, lon)
    t = summary["timing_ms_per_frame"]
    return {
        "world": str(world),
        "k": k,
        "frames": int(len(lat)),
        "fix_lateral_m": _median(lat),
        "fix_longitudinal_m": _median(lon),
        "fix_yaw_deg": _median(cols["fix_err_yaw_deg"]),
        "fix_within_1m_pct": float(100 * np.mean(np.nan_to_num(pos, nan=np.inf) <= 1.0)),
        "fused_position_median_m": summary["metrics"]["position_m"]["median"],
        "model_ms_per_frame": float(t.get("gafe_ms", 0) + t.get("lm_ms", 0)),
        "batch": summary.get("batch"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("worlds", nargs="+", type=Path)
    ap.add_argument("--k", nargs="+", type=int, default=[1, 5, 10])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--out", type=Path, default=Path("outputs/bench_multiframe"))
    args = ap.parse_args()
    rows = [run(w, k, args.frames, args.out / f"{w.name}_k{k}", args.checkpoint)
            for w in args.worlds for k in args.k]  # fmt: skip
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

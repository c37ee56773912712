"""Fused position error of a smooth run inside and outside a range of frames (e.g. the
frames that cross a misregistered region of the map), as JSON.

    python scripts/region_error.py RUN_DIR [RUN_DIR ...] --frames 73:268
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.eval.trajectory import position_errors
from sibcl_fg.sequential import read_frames_csv


def region_errors(frames_csv: Path, first: int, last: int) -> dict[str, dict[str, float]]:
    """Median / p95 position error (m) of the estimate (and the online pass, when the run has
    it) over the frames with index in [first, last], over the others, and over all."""
    c = read_frames_csv(frames_csv)
    idx = np.asarray(c["index"])
    inside = (idx >= first) & (idx <= last)
    out = {}
    for key in ("est", "online"):
        if f"{key}_east_m" not in c:
            continue
        gt = np.stack([c["gt_east_m"], c["gt_north_m"]], -1)
        e = position_errors(gt, np.stack([c[f"{key}_east_m"], c[f"{key}_north_m"]], -1))
        parts = {"inside": e[inside], "outside": e[~inside], "all": e}
        out[key] = {
            f"{name}_{stat}_m": float(fn(v)) if v.size else float("nan")
            for name, v in parts.items()
            for stat, fn in (("median", np.median), ("p95", lambda a: np.percentile(a, 95)))
        }
        out[key]["n_inside"] = int(inside.sum())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="smooth output folders (frames.csv)")
    ap.add_argument("--frames", required=True, help="FIRST:LAST frame indices (inclusive)")
    args = ap.parse_args()
    try:
        first, last = (int(v) for v in args.frames.split(":"))
    except ValueError:
        sys.exit(f"--frames: expected FIRST:LAST (integers), got {args.frames!r}")
    if first > last:
        sys.exit(f"--frames: FIRST ({first}) must be <= LAST ({last})")
    doc = {}
    for run in args.runs:
        csv_path = run / "frames.csv"
        if not csv_path.is_file():
            sys.exit(f"{csv_path}: not found (expected the output folder of sibcl-fg smooth)")
        doc[str(run)] = region_errors(csv_path, first, last)
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()

"""Signed bias of single-frame fixes in the vehicle and the map frame, by heading.

    python scripts/bias_report.py RUN_DIR [RUN_DIR ...] [--out FILE.json]

Each RUN_DIR is an `sibcl-fg evaluate` output (its per_frame.csv). Prints JSON: per run and
pooled, the signed lateral / longitudinal / yaw (vehicle frame: + = right of / ahead of the
truth, counter-clockwise) and east / north (map frame) errors with 95 % bootstrap intervals
of median and mean, the share of fixes left of the truth, and the same per heading sector
(E, N, W, S: the true camera heading within +-45 deg). A bias that keeps its sign in the
vehicle frame across headings is a learned pull (or a camera-side convention); one that keeps
its direction in the map frame is a map-side convention (or a map cue such as sun shadows).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.errors import DataError
from sibcl_fg.eval.metrics import signed_stats
from sibcl_fg.eval.per_frame import read_run

SECTORS = {"E": 0.0, "N": 90.0, "W": 180.0, "S": -90.0}
AXES = {"lateral_m": "lateral_m", "longitudinal_m": "longitudinal_m", "yaw_deg": "yaw_deg",
        "east_m": "east_m", "north_m": "north_m"}  # fmt: skip


def summarise(rows: list[dict]) -> dict:
    col = {k: np.array([r[k] for r in rows], np.float64) for k in AXES}
    out = {"n": len(rows)}
    out.update({k: signed_stats(v) for k, v in col.items()})
    out["left_pct"] = float(100.0 * np.mean(col["lateral_m"] < 0)) if rows else None
    return out


def report(runs: list[Path]) -> dict:
    doc: dict = {"runs": {}, "pooled": {}}
    pooled: list[dict] = []
    for run in runs:
        try:
            rows = read_run(run, need=("east_m", "north_m", "gt_heading_deg"))
        except DataError as err:
            sys.exit(str(err))
        doc["runs"][str(run)] = summarise(rows)
        pooled.extend(rows)
    doc["pooled"]["all"] = summarise(pooled)
    head = np.array([r["gt_heading_deg"] for r in pooled], np.float64)
    for name, c in SECTORS.items():
        d = (head - c + 180.0) % 360.0 - 180.0
        sel = [r for r, k in zip(pooled, np.abs(d) <= 45.0, strict=True) if k]
        doc["pooled"][f"heading_{name}"] = summarise(sel)
    return doc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    text = json.dumps(report(a.runs), indent=1)
    if a.out:
        a.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

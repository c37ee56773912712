"""Paired comparison of two ``sibcl-fg evaluate`` outputs on the same frames and priors.

    python scripts/compare_checkpoints.py A_DIR B_DIR [A_DIR2 B_DIR2 ...] [--lost-m 5]

Each pair of folders holds ``per_frame.csv`` of the same split and init seed, one per model.
The frames of all pairs are pooled (a frame of each pair counts once); printed as JSON: for
each model the medians of the lateral / longitudinal / position / yaw errors and the lost
share (position error over ``--lost-m``), and for the paired differences (B - A) a 95 %
bootstrap interval over the frames. A difference whose interval holds 0 is not a ranking.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def _errors(folder: Path) -> dict[str, np.ndarray]:
    with open(folder / "per_frame.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise SystemExit(f"{folder / 'per_frame.csv'}: no frames")
    key = [r["frame_id"] + "|" + r["init_lateral_m"] for r in rows]
    lat = np.array([abs(float(r["lateral_m"])) for r in rows])
    lon = np.array([abs(float(r["longitudinal_m"])) for r in rows])
    yaw = np.array([abs(float(r["yaw_deg"])) for r in rows])
    return {"key": np.array(key), "lateral_m": lat, "longitudinal_m": lon,
            "position_m": np.hypot(lat, lon), "yaw_deg": yaw}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", type=Path, help="A B pairs of evaluate outputs")
    ap.add_argument("--lost-m", type=float, default=5.0, help="m, a frame further off is lost")
    a = ap.parse_args()
    if len(a.folders) % 2:
        raise SystemExit("folders: expected pairs A B, got an odd number")
    cols = ("lateral_m", "longitudinal_m", "position_m", "yaw_deg")
    pooled: dict[str, list[np.ndarray]] = {f"{m}.{c}": [] for m in "AB" for c in cols}
    for fa, fb in zip(a.folders[::2], a.folders[1::2], strict=True):
        ea, eb = _errors(fa), _errors(fb)
        if list(ea["key"]) != list(eb["key"]):
            raise SystemExit(f"{fa} and {fb}: not the same frames and priors")
        for c in cols:
            pooled[f"A.{c}"].append(ea[c])
            pooled[f"B.{c}"].append(eb[c])
    v = {k: np.concatenate(x) for k, x in pooled.items()}
    out: dict[str, object] = {"n_frames": int(len(v["A.position_m"]))}
    for m in "AB":
        pos = v[f"{m}.position_m"]
        out[m] = {c: float(np.median(v[f"{m}.{c}"])) for c in cols}
        out[m]["lost_pct"] = float(100.0 * np.mean(~(pos <= a.lost_m)))
    rng = np.random.default_rng(0)
    diff: dict[str, object] = {}
    for c in (*cols, "lost"):
        if c == "lost":
            x, y = (100.0 * ~(v[f"{m}.position_m"] <= a.lost_m) for m in "AB")
            stat = np.mean
        else:
            x, y, stat = v[f"A.{c}"], v[f"B.{c}"], np.median
        idx = rng.integers(0, len(x), (2000, len(x)))
        boots = np.array([stat(y[i]) - stat(x[i]) for i in idx])
        lo, hi = np.percentile(boots, [2.5, 97.5])
        diff[c] = {"B_minus_A": float(stat(y) - stat(x)), "ci95": [float(lo), float(hi)]}
    out["difference"] = diff
    print(json.dumps(out, indent=2, allow_nan=True))


if __name__ == "__main__":
    main()

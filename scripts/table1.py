"""Table I with intervals, bias, lost frames and confidence, from `sibcl-fg evaluate` outputs.

    python scripts/table1.py NAME=RUN_DIR [NAME=RUN_DIR ...] [--group-by-style]
        [--calibrate-on NAME,NAME] [--cov-scale S] [--min-quality Q] [--out FILE.json]

Per run (and pooled per town style with ``--group-by-style``, style = the NAME's prefix before
``_``): lateral / longitudinal / yaw medians with 95 % bootstrap intervals, R@1m and R@1deg,
the share of lost frames (position error > 5 m), the signed bias (median with interval) and
the confidence of the fixes: AUC of the quality score, of -cost and of -sigma for "position
error < 1 m", the median NEES of the kept fixes and the share of good fixes among them.

``--calibrate-on`` fits, on those runs only (validation towns), the covariance scale that
brings the median NEES of the kept fixes to the chi-square median, and reports every run
under it; ``--cov-scale`` gives the scale instead. ``--min-quality``: fixes below are not kept.
Prints a Markdown table and writes the JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sibcl_fg.errors import DataError
from sibcl_fg.eval.confidence import (
    confidence_report,
    fit_cov_scale,
    kept_fixes,
    record_errors,
)
from sibcl_fg.eval.per_frame import read_run
from sibcl_fg.eval.single_frame import metrics_of_records


def _load(spec: str) -> tuple[str, list[dict]]:
    name, _, path = spec.partition("=")
    if not path:
        sys.exit(f"{spec}: expected NAME=RUN_DIR")
    try:
        return name, read_run(path)
    except DataError as err:
        sys.exit(str(err))


def summarise(rows: list[dict], cov_scale: float, min_quality: float) -> dict:
    m = metrics_of_records(rows)
    conf = confidence_report(rows, cov_scale=cov_scale, min_quality=min_quality)
    return {"metrics": m, "confidence": conf}


def _fmt(v: float | None, nd: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def row(name: str, s: dict) -> str:
    m, c = s["metrics"], s["confidence"]

    def med(axis: str) -> str:
        lo, hi = m["ci95_median"][axis]
        return f"{_fmt(m[axis]['median'])} [{_fmt(lo)}, {_fmt(hi)}]"

    sg = m["signed"]
    bias = f"{_fmt(sg['lateral']['median'])} / {_fmt(sg['longitudinal']['median'])}"
    return (
        f"| {name} | {m['n_frames']} | {med('lateral')} | {med('longitudinal')} | {med('yaw')} | "
        f"{m['lateral']['recall']['1']:.1f} / {m['longitudinal']['recall']['1']:.1f} | "
        f"{m['yaw']['recall']['1']:.1f} | {m['lost_pct']:.1f} | {bias} | "
        f"{_fmt(c['auc']['quality'])} / {_fmt(c['auc']['neg_cost'])} | "
        f"{_fmt(c['nees']['median'])} | {c['n_kept']} ({_fmt(c['kept_good_pct'], 0)} % good) |"
    )


HEADER = (
    "| run | frames | lat. median m [95 % CI] | lon. median m [95 % CI] | yaw median deg [95 % CI] "
    "| R@1m lat / lon % | R@1deg % | lost > 5 m % | signed bias lat / lon m "
    "| AUC quality / -cost | NEES median (kept) | kept (good) |\n" + "|---" * 12 + "|"
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--group-by-style", action="store_true")
    ap.add_argument("--calibrate-on", default="")
    ap.add_argument("--cov-scale", type=float, default=None)
    ap.add_argument("--min-quality", type=float, default=0.0)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    runs = dict(_load(s) for s in a.runs)
    scale = 1.0 if a.cov_scale is None else float(a.cov_scale)
    if a.calibrate_on:
        names = [n for n in a.calibrate_on.split(",") if n]
        missing = [n for n in names if n not in runs]
        if missing:
            sys.exit(f"--calibrate-on: no run named {missing}")
        rows = [r for n in names for r in runs[n]]
        keep = kept_fixes(rows, a.min_quality)
        e, P = record_errors(rows)
        fitted = fit_cov_scale(e[keep], P[keep])
        if fitted is None:
            sys.exit("--calibrate-on: no finite NEES to fit a covariance scale on")
        scale = fitted
    doc: dict = {"cov_scale": scale, "min_quality": a.min_quality, "runs": {}, "styles": {}}
    lines = [HEADER]
    for name, rows in runs.items():
        s = summarise(rows, scale, a.min_quality)
        doc["runs"][name] = s
        lines.append(row(name, s))
    if a.group_by_style:
        styles: dict[str, list[dict]] = {}
        for name, rows in runs.items():
            styles.setdefault(name.split("_")[0], []).extend(rows)
        for style, rows in styles.items():
            s = summarise(rows, scale, a.min_quality)
            doc["styles"][style] = s
            lines.append(row(f"**{style} (all)**", s))
    print("\n".join(lines))
    print(f"\ncovariance scale {scale:.4g}; min quality {a.min_quality}")
    if a.out:
        a.out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()

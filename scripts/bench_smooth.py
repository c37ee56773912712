"""End-to-end speed and accuracy of the sequential localizer on synthetic drives; print JSON.

    .venv/bin/python scripts/bench_smooth.py --data data/seq/downtown_302 [--data ...] \
        [--modes odometry,single,offline] [--checkpoint PT] [--threads N] [--out FILE] \
        [key=value ...]

For each world (its first drive) and mode: frames, length, frames per second and the time per
frame by stage (load, odometry, sample, GaFE, LM, fusion, batch), the fixes used / rejected,
and the errors (median / p95 position, lateral, longitudinal, yaw; ATE; drift slope in m per
100 m) of the estimate, of the prior and of the fixes; for offline also its online pass. Goal
(issue: sequential localizer): offline >= 2 frames/s at the default sizes on 2 cores. The
runs are written under ``--work`` (default outputs/bench_smooth/<world>/<mode>).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from sibcl_fg.sequential import load_model, load_smooth_config, smooth


def first_drive(root: Path) -> str:
    raw = root / "raw_data"
    for date in sorted(p for p in raw.iterdir() if p.is_dir()):
        drives = sorted(p.name for p in date.iterdir() if p.is_dir() and "_drive_" in p.name)
        if drives:
            return drives[0]
    raise SystemExit(f"{raw}: no <date>/<date>_drive_<NNNN>_sync folder")


def brief(m: dict | None) -> dict | None:
    if not m:
        return None
    keys = ("position_m", "lateral_m", "longitudinal_m", "yaw_deg")
    out = {k: {"median": m[k]["median"], "p95": m[k]["p95"]} for k in keys}
    out.update({k: m[k] for k in ("ate_rmse_m", "drift_m_per_100m", "length_m", "n_frames")})
    return out


def never_worse(results: list[dict], tol: float = 0.05) -> list[dict]:
    """Per world: the fused offline median position error against the better of KISS-ICP
    alone (mode odometry, same start) and the single-frame fixes alone (mode single); the
    goal is ``offline <= (1 + tol) * min(odometry, single)``. Worlds lacking one of the three
    modes are left out."""
    rows = []
    for world in dict.fromkeys(r["world"] for r in results):
        med = {r["mode"]: r["estimate"]["position_m"]["median"] for r in results
               if r["world"] == world and r["estimate"] and not r["label"]}  # fmt: skip
        if not {"odometry", "single", "offline"} <= med.keys():
            continue
        best = min(med["odometry"], med["single"])
        off = next(r for r in results if r["world"] == world and r["mode"] == "offline")
        rows.append({
            "world": world, "odometry_m": med["odometry"], "single_m": med["single"],
            "offline_m": med["offline"], "online_m": (off["online"] or {}).get(
                "position_m", {}).get("median"),
            "better_input": "odometry" if med["odometry"] <= med["single"] else "single",
            "ratio_to_better_input": med["offline"] / best if best > 0 else None,
            "never_worse": med["offline"] <= (1 + tol) * best,
            "fallback_to_odometry": (off.get("batch") or {}).get("fallback_to_odometry"),
            "referee": (off.get("batch") or {}).get("referee"),
        })  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="world roots")
    ap.add_argument("--modes", default="offline")
    ap.add_argument("--checkpoint", default="")
    ap.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads of the localizer (0: its torch_threads default)",
    )
    ap.add_argument("--work", default="outputs/bench_smooth")
    ap.add_argument("--out", help="also write the JSON here")
    ap.add_argument("--label", default="", help="run folder suffix (scenarios: outliers, gap)")
    ap.add_argument("overrides", nargs="*", help="SmoothConfig key=value")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)  # the model's load; runs get torch_threads
        args.overrides = [f"torch_threads={args.threads}", *args.overrides]
    model = path = None
    results = []
    for root in map(Path, args.data):
        drive = first_drive(root)
        for mode in args.modes.split(","):
            cfg = load_smooth_config(None, args.overrides, root=str(root), drive=drive,
                                     mode=mode, checkpoint=args.checkpoint)  # fmt: skip
            if mode != "odometry" and model is None:
                model, path, _ = load_model(cfg)
            t0 = time.perf_counter()
            m = None if mode == "odometry" else model
            run_dir = (
                Path(args.work) / root.name / (mode + (f"_{args.label}" if args.label else ""))
            )
            s = smooth(cfg, run_dir, model=m, checkpoint_path=path)
            print(f"[bench_smooth] {root.name} {mode}: {time.perf_counter() - t0:.0f} s",
                  file=sys.stderr)  # fmt: skip
            results.append({
                "world": root.name, "drive": drive, "mode": mode, "n_frames": s["n_frames"],
                "frames_per_s": s["frames_per_s"], "ms_per_frame": s["timing_ms_per_frame"],
                "fixes": s["fixes"], "estimate": brief(s["metrics"]),
                "online": brief(s.get("metrics_online")), "prior": brief(s["metrics_prior"]),
                "fixes_alone": brief(s["metrics_fixes"]), "calibration": s.get("calibration"),
                "outages": s.get("outages"), "simulated_outliers": s.get("simulated_outliers"),
                "batch": s.get("batch"), "label": args.label, "overrides": args.overrides,
                "run_dir": str(run_dir),
            })  # fmt: skip
    doc = {"benchmark": "sibcl-fg smooth end to end", "threads": args.threads,
           "goal_frames_per_s_offline": {"K=1": 3.0, "K=5": 2.0}, "runs": results,
           "never_worse": never_worse(results)}  # fmt: skip
    text = json.dumps(doc, indent=2, default=float)
    if args.out:
        Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

"""Table II-style ablation of SIBCL on the synthetic world: each variant is trained from scratch
with the same budget and inputs, then evaluated on the same held-out frames.

Variants (one switch each from the baseline: light encoder, shared weights, PAB, LiDAR points):
``baseline``, ``separate`` (two GaFEs), ``no_pab`` (RPRB only), ``flat_ground`` (points
back-projected on a ground plane, HighlyAccurate's assumption), ``vgg16`` (the public code's
encoder, random init: no ImageNet weights here) and ``contrast`` (the point contrast loss of the
campaign, weight 0.5: what the dense supervision buys per CPU-hour; with ``--config
configs/campaign.yaml`` both rows fine-tune the bundled model).

    .venv/bin/python scripts/run_ablation.py --train data/train_all \
        --eval data/eval/suburb_201 data/eval/downtown_202 data/eval/rural_203 \
        --split eval_sub_files.txt --minutes 8 --out outputs/ablation

Each variant trains in ``OUT/<variant>/`` (``--resume`` continues a stopped one; a finished
one is skipped), is evaluated into ``OUT/<variant>/eval_<town>/`` and the merged results go to
``OUT/ablation.json`` and ``OUT/ablation.md`` (printed as JSON on stdout).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

VARIANTS: dict[str, list[str]] = {
    "baseline": [],
    "separate": ["model.shared_weights=false"],
    "no_pab": ["model.pab=false"],
    "flat_ground": ["model.points=flat_ground"],
    "vgg16": ["model.encoder=vgg16"],
    "contrast": ["model.contrast_weight=0.5"],
}


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True)


def pooled(per_frame: list[Path]) -> dict:
    """Table I metrics over the frames of several per_frame.csv files."""
    from sibcl_fg.eval.metrics import POSITION_THRESHOLDS_M, YAW_THRESHOLDS_DEG, axis_stats
    from sibcl_fg.eval.per_frame import read_per_frame_csv

    rows = [r for p in per_frame for r in read_per_frame_csv(p)]

    def col(name: str) -> np.ndarray:
        return np.asarray([float(r[name]) for r in rows], np.float64)

    out = {"n_frames": len(rows)}
    for axis, th in (("lateral", POSITION_THRESHOLDS_M), ("longitudinal", POSITION_THRESHOLDS_M),
                     ("yaw", YAW_THRESHOLDS_DEG)):  # fmt: skip
        key = "yaw_deg" if axis == "yaw" else f"{axis}_m"
        out[axis] = axis_stats(col(key), th)
        out[f"{axis}_init"] = axis_stats(col(f"init_{key}"), th)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--train", default="data/train_all", help="training world root")
    ap.add_argument("--eval", nargs="+", required=True, help="held-out world roots")
    ap.add_argument("--split", default="eval_sub_files.txt", help="split file in each eval root")
    ap.add_argument("--minutes", type=float, default=8.0, help="training budget per variant")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--out", default="outputs/ablation")
    ap.add_argument("--config", default="configs/sibcl_light.yaml")
    ap.add_argument("--init-seed", type=int, default=1)
    ap.add_argument(
        "--train-args",
        default="data.sample.image_size=[416,128] data.sample.n_points=1000 "
        "data.sample.sat_size_px=256 model.solver.iterations=10 optim.lr=2e-4 batch_size=3 "
        "val_every=100000 num_workers=1 data.layout=patches",
        help="overrides shared by every variant",
    )
    ap.add_argument(
        "--eval-args",
        default="sample.n_points=5000 sample.sat_size_px=512 model.solver.iterations=20",
    )
    args = ap.parse_args()
    out = Path(args.out)
    exe = str(Path(sys.executable).with_name("sibcl-fg"))
    results = {}
    for name in args.variants.split(","):
        vdir = out / name
        done = vdir / "done"
        if not done.is_file():
            resume = ["--resume"] if (vdir / "last.pt").is_file() else []
            cmd = [exe, "train", "--config", args.config, "--out", str(vdir), *resume,
                   f"data.root={args.train}", f"max_time_s={args.minutes * 60:.0f}",
                   *args.train_args.split(), *VARIANTS[name]]  # fmt: skip
            run(cmd)
            done.write_text("trained\n")
        per_frame = []
        for root in args.eval:
            town = Path(root).name
            edir = vdir / f"eval_{town}"
            if not (edir / "per_frame.csv").is_file():
                run([exe, "evaluate", "--data", root, "--split", str(Path(root) / args.split),
                     "--checkpoint", str(vdir / "last.pt"), "--init-seed", str(args.init_seed),
                     "--out", str(edir), *args.eval_args.split()])  # fmt: skip
            per_frame.append(edir / "per_frame.csv")
        log_lines = (vdir / "log.jsonl").read_text().splitlines()
        steps = max(json.loads(line).get("step", 0) for line in log_lines)
        results[name] = {"train_steps": steps, **pooled(per_frame)}
    table = [
        "| variant | steps | lat. median (m) | lat. R@1m (%) | lon. median (m) | lon. R@1m (%) "
        "| yaw median (deg) | yaw R@1deg (%) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in results.items():
        table.append(
            f"| {name} | {r['train_steps']} | {r['lateral']['median']:.2f} | "
            f"{r['lateral']['recall']['1']:.1f} | {r['longitudinal']['median']:.2f} | "
            f"{r['longitudinal']['recall']['1']:.1f} | {r['yaw']['median']:.2f} | "
            f"{r['yaw']['recall']['1']:.1f} |"
        )
    f = next(iter(results.values()))
    lat, lon, yaw = f["lateral_init"], f["longitudinal_init"], f["yaw_init"]
    table.append(
        f"| (initial prior) | - | {lat['median']:.2f} | {lat['recall']['1']:.1f} | "
        f"{lon['median']:.2f} | {lon['recall']['1']:.1f} | {yaw['median']:.2f} | "
        f"{yaw['recall']['1']:.1f} |"
    )
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "ablation.md").write_text("\n".join(table) + "\n")
    print(json.dumps(results, indent=2))
    print("\n".join(table), file=sys.stderr)


if __name__ == "__main__":
    main()

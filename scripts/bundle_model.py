"""Bundle a trained checkpoint as the package's default model (sibcl_fg/assets/).

Drops the optimizer and RNG state (the bundle is for inference and fine-tuning), keeps the
model weights, model config and training config, and writes next to it the training config as
YAML and the given evaluation metrics.json files.

    python scripts/bundle_model.py outputs/train_default/best.pt [--eval NAME=metrics.json ...]
        [--out-dir DIR]   (a candidate elsewhere, e.g. to run it in the loop before bundling)
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import torch
import yaml

from sibcl_fg.checkpoint import load_checkpoint, model_config_of
from sibcl_fg.config import parse_overrides, to_dict
from sibcl_fg.io import atomic_write_bytes, atomic_write_text

ASSETS = Path(__file__).resolve().parents[1] / "sibcl_fg" / "assets"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--eval", nargs="*", default=[], help="NAME=path/to/metrics.json")
    ap.add_argument("--name", default="sibcl_default")
    ap.add_argument(
        "--out-dir", type=Path, default=ASSETS, help="folder (default: the package's assets)"
    )
    ap.add_argument(
        "--model",
        nargs="*",
        default=["solver.iterations=20"],
        help="test-time overrides of the stored model config (default: the paper's 20 LM "
        "iterations a level; training used fewer)",
    )
    args = ap.parse_args()
    if not args.out_dir.is_dir():
        raise SystemExit(f"--out-dir {args.out_dir}: not a folder")
    ckpt = load_checkpoint(args.checkpoint)
    bundle = {k: v for k, v in ckpt.items() if k not in ("optimizer", "rng")}
    # the model config a user of the bundle gets (checked against the weights on load)
    bundle["model_config"] = to_dict(model_config_of(bundle, parse_overrides(args.model)))
    bundle["extra"] = {**dict(bundle.get("extra") or {}), "bundled_from": str(args.checkpoint)}
    buf = io.BytesIO()
    torch.save(bundle, buf)
    out = args.out_dir
    atomic_write_bytes(out / f"{args.name}.pt", buf.getvalue())
    atomic_write_text(
        out / f"{args.name}.yaml", yaml.safe_dump(bundle["train_config"], sort_keys=False)
    )
    evals = {}
    for item in args.eval:
        name, _, path = item.partition("=")
        evals[name] = json.loads(Path(path).read_text())
    meta = {"step": bundle["step"], "best_val": bundle["best_val"], "eval": evals}
    atomic_write_text(out / f"{args.name}_eval.json", json.dumps(meta, indent=1))
    size_mb = (out / f"{args.name}.pt").stat().st_size / 2**20
    print(f"wrote {out / (args.name + '.pt')} ({size_mb:.1f} MB), step {bundle['step']}")


if __name__ == "__main__":
    main()

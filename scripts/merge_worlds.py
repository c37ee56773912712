"""Merge several synthetic worlds into one KITTI-CVL root (symlinks) for training.

Each world's `raw_data/<date>` and `satmap/<date>` are linked (dates differ between towns),
`train_files.txt` gets every frame of every drive (train + test1 lines of each world, without
offsets), `val_files.txt` the worlds' val lines, or, with `--val WORLD ...`, every
`--val-every`-th frame of those validation towns instead (their folders are linked too; their
frames never enter `train_files.txt`). Tiles are not merged (towns share the same origin, so
their XYZ tiles collide): use the `patches` layout on the merged root. Rerunning it on the same
OUT adds the worlds that are new and rewrites the split files.

    python scripts/merge_worlds.py OUT WORLD [WORLD ...] [--val VWORLD ...] [--val-every 3]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def _frames(split: Path) -> list[str]:
    """Frame keys of a split file (offsets dropped); [] when the file does not exist."""
    if not split.is_file():
        return []
    return [ln.split()[0] for ln in split.read_text().splitlines() if ln.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("worlds", type=Path, nargs="+")
    ap.add_argument("--val", type=Path, nargs="*", default=[], help="validation towns")
    ap.add_argument("--val-every", type=int, default=3, help="every k-th frame of --val towns")
    args = ap.parse_args()
    if args.val_every < 1:
        raise SystemExit(f"--val-every must be >= 1, got {args.val_every}")
    out: Path = args.out
    (out / "raw_data").mkdir(parents=True, exist_ok=True)
    (out / "satmap").mkdir(parents=True, exist_ok=True)
    train, val = [], []
    val_towns = [v.resolve() for v in args.val]
    for world in [*args.worlds, *args.val]:
        if not (world / "world.json").is_file():
            raise SystemExit(f"{world}: not a synthetic world (no world.json)")
        for sub in ("raw_data", "satmap"):
            for d in sorted((world / sub).iterdir()):
                if d.is_dir():
                    link = out / sub / d.name
                    if link.exists() or link.is_symlink():
                        if link.resolve() != d.resolve():
                            raise SystemExit(f"{link}: date folder {d.name} exists in two worlds")
                        continue
                    os.symlink(d.resolve(), link)
        if world.resolve() in val_towns:
            frames = _frames(world / "train_files.txt") + _frames(world / "test1_files.txt")
            val += frames[:: args.val_every]
            continue
        for name, dest in (
            ("train_files.txt", train),
            ("test1_files.txt", train),
            ("val_files.txt", [] if val_towns else val),
        ):
            dest += _frames(world / name)
    (out / "train_files.txt").write_text("\n".join(train) + "\n")
    (out / "val_files.txt").write_text("\n".join(val) + "\n")
    meta = json.loads((args.worlds[0] / "world.json").read_text())
    meta["merged_from"] = [str(w) for w in args.worlds]
    (out / "world.json").write_text(json.dumps(meta, indent=1))
    print(f"{out}: {len(train)} train, {len(val)} val frames from {len(args.worlds)} worlds")


if __name__ == "__main__":
    main()

"""The description of a written world: split files (KITTI-CVL / HighlyAccurate) and
``world.json`` (generator, configs, towns, drives, conventions)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg.geometry.geodesy import LocalFrame
from sibcl_fg.io import atomic_write_text
from sibcl_fg.synth.kitti_files import DAY_START_S, SATMAP_CONVENTION, SATMAP_SIZE_PX, jsonable
from sibcl_fg.synth.world import CLASSES, GENERATOR_VERSION, TOWN_STYLES

EXPORT_VERSION = "1"
TEST_SHIFT_M = 20.0  # m, scale of the first two numbers of a test line
TEST_YAW_DEG = 10.0  # deg, scale of the third


@dataclass
class DriveExport:
    """What was written of one drive."""

    folder: str  # <date>_drive_<NNNN>_sync
    name: str  # the drive generator's name
    number: int
    n_frames: int
    t_start_s: float
    t_end_s: float
    sun_dir_enu: list[float]
    frame_keys: list[str]  # "<date>/<drive>/<frame>.png"


@dataclass
class TownExport:
    """What was written of one town (its drives included)."""

    role: str  # "main" or "test"
    date: str
    style: str
    seed: int
    frame: LocalFrame
    town_config: dict
    mosaic: dict
    tiles: list[list[int]]
    truth_alt0_m: float
    drives: list[DriveExport]

    def summary(self) -> dict[str, Any]:
        """The town's entry of world.json."""
        f = self.frame
        return {
            "role": self.role,
            "date": self.date,
            "style": self.style,
            "seed": self.seed,
            "config": self.town_config,
            "local_frame": {
                "lat0_deg": f.lat0,
                "lon0_deg": f.lon0,
                "alt0_m": f.alt0,
                "mercator_scale": f.scale,
            },
            "mosaic": self.mosaic,
            "tiles": self.tiles,
            "drives": [
                {
                    "folder": d.folder,
                    "name": d.name,
                    "number": d.number,
                    "frames": d.n_frames,
                    "t_start_s": d.t_start_s,
                    "t_end_s": d.t_end_s,
                    "sun_dir_enu": d.sun_dir_enu,
                }
                for d in self.drives
            ],
        }


def make_splits(towns: Sequence[TownExport]) -> dict[str, list[str]]:
    """Main town: every drive but the last -> train (every 10th of those frames -> val), the
    last -> test1; test towns -> test2."""
    train: list[str] = []
    test1: list[str] = []
    test2: list[str] = []
    for te in towns:
        if te.role == "test":
            for d in te.drives:
                test2 += d.frame_keys
            continue
        for d in te.drives[:-1]:
            train += d.frame_keys
        if te.drives:
            test1 += te.drives[-1].frame_keys
    val = [k for i, k in enumerate(train) if i % 10 == 9]
    train = [k for i, k in enumerate(train) if i % 10 != 9]
    return {"train": train, "val": val, "test1": test1, "test2": test2}


def write_split_files(out_root: str | Path, splits: dict[str, list[str]], seed: int) -> None:
    """``{train,val,test1,test2}_files.txt``; test lines carry three fixed draws in [-1, 1]."""
    out_root = Path(out_root)
    rng = np.random.default_rng([int(seed), 106])
    for name in ("train", "val", "test1", "test2"):
        keys = splits.get(name, [])
        if name.startswith("test"):
            offs = rng.uniform(-1.0, 1.0, (len(keys), 3))
            text = "".join(
                f"{k} {a + 0.0:.6f} {b + 0.0:.6f} {c + 0.0:.6f}\n"
                for k, (a, b, c) in zip(keys, offs, strict=True)
            )
        else:
            text = "".join(f"{k}\n" for k in keys)
        atomic_write_text(out_root / f"{name}_files.txt", text)


def write_world(
    out_root: str | Path,
    towns: Sequence[TownExport],
    config: dict[str, Any],
    seed: int,
) -> dict[str, Any]:
    """Split files and ``world.json`` of an export; returns the JSON document."""
    from sibcl_fg import __version__

    out_root = Path(out_root)
    splits = make_splits(towns)
    write_split_files(out_root, splits, seed)
    alt0s = {t.truth_alt0_m for t in towns}
    if len(alt0s) > 1:
        raise ValueError(f"towns of one export must share truth_alt0_m, got {sorted(alt0s)}")
    doc = {
        "generator": "sibcl_fg.synth",
        "generator_version": GENERATOR_VERSION,
        "export_version": EXPORT_VERSION,
        "package_version": __version__,
        "seed": int(seed),
        "config": jsonable(config),
        "classes": dict(CLASSES),
        "towns": [t.summary() for t in towns],
        "truth_alt0_m": towns[0].truth_alt0_m if towns else 0.0,
        "truth": {
            "class_png": "truth/{z}/{x}/{y}_class.png: uint8 class id (classes) of the top "
            "surface seen straight down through each pixel centre, the drives' world (parked "
            "cars, no moving cars, no misregistration); poles and sign plates, thinner than a "
            "pixel, are written into every pixel they touch",
            "height_png": "truth/{z}/{x}/{y}_height.png: uint16 v, altitude = truth_alt0_m + "
            "v / 100 m in the OXTS alt frame (local z + alt0); v = 0: no surface",
        },
        "satellite": {
            "tiles": "tiles/{z}/{x}/{y}.png: XYZ tiles, 256 * scale px, RGB",
            "satmap": "satmap/<date>/<drive>/<frame>.png: 1280 x 1280 px at the tiles' zoom, scale",
            "satmap_size_px": SATMAP_SIZE_PX,
            "satmap_centre": SATMAP_CONVENTION,
            "satmap_centre_uv": (SATMAP_SIZE_PX - 1) / 2,
        },
        "gt_poses": "gt_poses/<drive>.txt: per frame the 12 numbers (row-major 3x4) of "
        "T_cam2enu, the image_02 camera pose in the town's local ENU frame (x east, y north, "
        "z up: KITTI devkit scaled Mercator at local_frame, z = alt - alt0_m)",
        "timestamps": f"<date> {DAY_START_S // 3600:02d}:00:00 + world-clock t (s); date "
        "2030_01_<DD>, DD = 1 + (seed + 7 * style_index) % 28, style_index in "
        f"{list(TOWN_STYLES)}",
        "splits": {
            "train": "main town, every drive but the last, minus val",
            "val": "every 10th frame (index % 10 == 9) of the main town's train drives",
            "test1": "main town, last drive",
            "test2": "test town (another area), all drives",
            "test_line": "<date>/<drive>/<frame>.png a b c; a: longitudinal shift / 20 m, b: "
            "lateral shift / 20 m, c: yaw / 10 deg, fixed draws in [-1, 1]",
            "counts": {k: len(v) for k, v in splits.items()},
        },
    }
    atomic_write_text(out_root / "world.json", json.dumps(doc, indent=2) + "\n")
    return doc

"""The main job (`sibcl-fg demo`). Until the sequential localizer and the report exist, it runs
the geometry core on the real KITTI OXTS log when one is at hand and says what is still missing."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from sibcl_fg.config import atomic_write_text

log = logging.getLogger(__name__)

SHARED_OXTS = (
    Path(__file__).resolve().parents[1]
    / ".."
    / "shared"
    / "data"
    / "kitti_raw"
    / "2011_09_26"
    / "2011_09_26_drive_0001_sync"
    / "oxts"
)

MISSING = [
    "the demo drive and the single-frame evaluation in the demo (issue: main job); meanwhile run"
    " `sibcl-fg synth` and `sibcl-fg evaluate` (README)",
    "KISS-ICP + GTSAM fusion, `sibcl-fg smooth` (issue: sequential localizer)",
    "plots and report (issue: main job)",
]


def run_demo(out: Path) -> dict:
    """Run what exists end to end, write `summary.json` under `out/<timestamp>/`."""
    from sibcl_fg.data.oxts import read_oxts_dir, read_timestamps
    from sibcl_fg.geometry.geodesy import latlon_to_tile, meters_per_pixel, oxts_to_poses

    run_dir = Path(out) / time.strftime("%Y%m%d-%H%M%S")
    summary: dict = {"missing": MISSING}
    if SHARED_OXTS.is_dir():
        oxts = read_oxts_dir(SHARED_OXTS)
        stamps = read_timestamps(SHARED_OXTS / "timestamps.txt")
        T_imu2enu = oxts_to_poses(oxts)
        steps = np.linalg.norm(np.diff(T_imu2enu[:, :2, 3], axis=0), axis=1)
        yaw = np.unwrap(np.arctan2(T_imu2enu[:, 1, 0], T_imu2enu[:, 0, 0]))
        lat0, lon0 = oxts[0, 0], oxts[0, 1]
        summary["kitti_drive_0001"] = {
            "frames": int(len(oxts)),
            "duration_s": float(stamps[-1] - stamps[0]),
            "path_length_m": float(steps.sum()),
            "heading_change_deg": float(np.degrees(yaw[-1] - yaw[0])),
            "meters_per_pixel_z18_s2": float(meters_per_pixel(lat0, 18, 2)),
            "xyz_tile_z18": [int(v) for v in latlon_to_tile(lat0, lon0, 18)],
        }
        log.info("KITTI drive 0001 OXTS: %s", summary["kitti_drive_0001"])
    else:
        log.warning("no real KITTI OXTS log at %s: skipping the geometry check", SHARED_OXTS)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    print("sibcl-fg demo: geometry check done; still missing from the demo:")
    for item in MISSING:
        print(f"  - {item}")
    print(f"summary written to {run_dir / 'summary.json'}")
    return summary

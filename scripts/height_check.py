"""Model-free check of the data chain: which vehicle-frame pose offset best aligns a frame's
LiDAR points with the synthetic world's truth top-surface raster; prints the medians.

    python scripts/height_check.py WORLD_ROOT [N_FRAMES]

For N frames of WORLD_ROOT's eval_sub_files.txt (tiles layout), the robust height misfit
mean(min(|z_point - z_raster(uv)|, 1 m)) is evaluated on a grid of offsets (forward / left
+-1.5 m by 0.1 m, yaw +-2 deg by 0.25 deg) around the true pose; the best offset per frame is
reported (median and mean over frames). 0 means the LiDAR -> IMU -> map chain is consistent.
The check has its own bias along the view direction: walls are seen from the street side
only, so shifting the points toward the vehicle lets low wall points match the street.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from sibcl_fg.data.build import SampleConfig
from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset
from sibcl_fg.data.oxts import read_oxts_packet
from sibcl_fg.data.satmap import XyzTileMap
from sibcl_fg.geometry.satellite import body_to_sat_uv


def best_offset(ds: KittiCVLDataset, hmap: XyzTileMap, alt0: float, idx: int) -> list[float]:
    s, f = ds[idx], ds.frames[idx]
    lat, lon, alt = read_oxts_packet(ds.frame_paths(f)["oxts"])[:3]
    H = hmap.crop(float(lat), float(lon), 512).image.astype(np.float64)
    H = np.where(H > 0, alt0 + H / 100.0, np.nan)
    pts = s.points_level()[s.points_mask].double().numpy()
    z = alt + pts[:, 2]
    gt = s.pose_gt.data.double().numpy()
    steps = np.arange(-1.5, 1.51, 0.1)
    yaws = np.radians(np.arange(-2.0, 2.01, 0.25))
    c, sn = math.cos(gt[2]), math.sin(gt[2])
    best = (math.inf, 0.0, 0.0, 0.0)
    for dyaw in yaws:
        for dx in steps:
            e = gt[0] + c * dx - sn * steps
            n = gt[1] + sn * dx + c * steps
            poses = np.stack([e, n, np.full_like(e, gt[2] + dyaw)], -1)
            pp = np.ascontiguousarray(np.broadcast_to(pts, (len(steps), *pts.shape)))
            uv = body_to_sat_uv(pp, poses, s.sat_proj.double())
            u = np.clip(np.round(uv[..., 0]).astype(int), 0, 511)
            v = np.clip(np.round(uv[..., 1]).astype(int), 0, 511)
            cost = np.nanmean(np.minimum(np.abs(z[None] - H[v, u]), 1.0), axis=1)
            k = int(np.nanargmin(cost))
            if cost[k] < best[0]:
                best = (float(cost[k]), float(dx), float(steps[k]), math.degrees(dyaw))
    return [best[1], best[2], best[3]]


def main() -> None:
    root = Path(sys.argv[1])
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    alt0 = json.loads((root / "world.json").read_text())["truth_alt0_m"]
    cfg = KittiCVLConfig(root=root, split="eval_sub_files.txt", layout="tiles",
                         sample=SampleConfig(n_points=5000, sat_size_px=512))  # fmt: skip
    ds = KittiCVLDataset(cfg)
    hmap = XyzTileMap(root / "truth", 18, 2, mode="raw", suffix="_height.png")
    rows = np.array([best_offset(ds, hmap, alt0, int(i))
                     for i in np.linspace(0, len(ds) - 1, n).astype(int)])  # fmt: skip
    med, mean = np.median(rows, 0), rows.mean(0)
    keys = ("forward_m", "left_m", "yaw_deg")
    doc = {"world": str(root), "frames": n, "median": dict(zip(keys, med.tolist(), strict=True)),
           "mean": dict(zip(keys, mean.tolist(), strict=True))}  # fmt: skip
    print(json.dumps(doc))


if __name__ == "__main__":
    main()

"""Terrain of a town at ``cfg.terrain_res_m``: large-scale slopes, 5-15 m bumps, road surfaces
smoothed across their width with a slight crown, everything off the road raised by the curb
height (styles with curbs) and given a small-scale relief (:data:`ROUGHNESS_M`), and the
ground flattened under each building."""

from __future__ import annotations

import math

import cv2
import numpy as np

from sibcl_fg.synth.geom2d import resample
from sibcl_fg.synth.raster import CV_SCALE, CV_SHIFT, Grid
from sibcl_fg.synth.styles import ROAD_CLASSES
from sibcl_fg.synth.world import CLASSES, Terrain, TownConfig

ROUGHNESS_M = {"rural": 0.12, "suburb": 0.0, "downtown": 0.0}
"""m, 1-sigma small-scale relief off the road by style (TownConfig.terrain_rough_m None):
meadows, furrows and verges; a LiDAR sees it as 3-D structure where the ground would be a
plane (the rural ground was one, and KISS-ICP slid along it)."""
ROUGH_CORR_M = 0.8  # m, correlation length of that relief
ROUGH_RAMP_M = 1.5  # m from the road edge over which it ramps in


def _roughness(cfg: TownConfig, m: int, sigma_m: float) -> np.ndarray:
    """(m, m) float32 correlated relief of 1-sigma ``sigma_m``, from its own random stream
    (seeded by the town seed) so that every other draw of the town stays as it was."""
    rng = np.random.default_rng([int(cfg.seed), 0x7E55, 3])
    z = rng.standard_normal((m, m)).astype(np.float32)
    z = cv2.GaussianBlur(z, (0, 0), ROUGH_CORR_M / cfg.terrain_res_m)
    return z * np.float32(sigma_m / max(float(z.std()), 1e-12))


def make_terrain(
    cfg: TownConfig,
    rng: np.random.Generator,
    ext: float,
    ground: np.ndarray,
    g: Grid,
    curbs: bool,
) -> Terrain:
    """The height raster: slopes and bumps, roads smoothed and crowned, curbs raised."""
    res = cfg.terrain_res_m
    m = int(round(2 * ext / res))
    xs = (-ext + (np.arange(m) + 0.5) * res).astype(np.float32)
    ys = (ext - (np.arange(m) + 0.5) * res).astype(np.float32)
    X, Y = np.meshgrid(xs, ys)
    size = cfg.size_m
    slope = cfg.terrain_slope_m
    phi = rng.uniform(0, 2 * np.pi)
    h = (0.5 * slope / (size / 2)) * (X * math.cos(phi) + Y * math.sin(phi))
    for _ in range(2):
        lam, d, ph = rng.uniform(1.2, 2.5) * size, rng.uniform(0, 2 * np.pi), rng.uniform(0, 6.3)
        h += 0.25 * slope * np.sin((2 * np.pi / lam) * (X * math.cos(d) + Y * math.sin(d)) + ph)
    n_b = 6
    for _ in range(n_b):
        lam, d, ph = rng.uniform(5.0, 15.0), rng.uniform(0, 2 * np.pi), rng.uniform(0, 6.3)
        amp = cfg.terrain_bump_m / math.sqrt(n_b) * rng.uniform(0.7, 1.3)
        h += amp * np.sin((2 * np.pi / lam) * (X * math.cos(d) + Y * math.sin(d)) + ph)
    h = h.astype(np.float32)
    # road mask at terrain resolution
    road_fine = np.isin(ground, [CLASSES[c] for c in ROAD_CLASSES]).astype(np.uint8) * 255
    road_frac = cv2.resize(road_fine, (m, m), interpolation=cv2.INTER_AREA)
    road = (road_frac >= 128).astype(np.uint8)
    sig = 4.0 / res
    wt = cv2.GaussianBlur(road.astype(np.float32), (0, 0), sig)
    sm = cv2.GaussianBlur(h * road, (0, 0), sig) / np.maximum(wt, 1e-6)
    sm = np.where(wt > 1e-3, sm, h)
    d_in = cv2.distanceTransform(road, cv2.DIST_L2, 5) * res
    crown = 0.04 * (1 - (1 - np.clip(d_in / 3.5, 0, 1)) ** 2)
    d_out = cv2.distanceTransform(1 - road, cv2.DIST_L2, 5) * res
    w = np.clip(d_out / 8.0, 0, 1)
    raise_m = cfg.curb_height_m if curbs else 0.0
    off_road = (1 - w) * sm + w * h + raise_m
    rough_m = cfg.terrain_rough_m
    if rough_m is None:
        rough_m = ROUGHNESS_M.get(cfg.style, 0.0)
    if rough_m > 0:  # from the road edge on: ramps in over ROUGH_RAMP_M
        off_road = off_road + np.clip(d_out / ROUGH_RAMP_M, 0, 1) * _roughness(cfg, m, rough_m)
    heights = np.where(road > 0, sm + crown, off_road)
    heights = heights.astype(np.float32)
    return Terrain(xmin=-ext, ymax=ext, res_m=res, heights_m=heights)


def settle_buildings(terrain: Terrain, footprints: list[np.ndarray]) -> np.ndarray:
    """Flatten the terrain under each footprint (in place), then return each building's base
    z: the lowest terrain along its outline and under it."""
    tg = Grid(terrain.xmin, terrain.ymax, terrain.res_m, terrain.heights_m.shape[0])
    masks = []
    for fp in footprints:
        p = tg.px(fp)
        c0, r0 = np.maximum(np.floor(p.min(0)).astype(int) - 2, 0)
        c1, r1 = np.minimum(np.ceil(p.max(0)).astype(int) + 3, tg.n)
        win = terrain.heights_m[r0:r1, c0:c1]
        mask = np.zeros(win.shape, np.uint8)
        q = np.round((p - [c0, r0]) * CV_SCALE).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [q], 1, cv2.LINE_8, CV_SHIFT)
        if mask.any():
            win[mask > 0] = win[mask > 0].min()
        masks.append((r0, c0, mask))
    # every footprint is flat before any base is read: neighbours may share terrain cells
    base = np.zeros(len(footprints))
    for i, (fp, (r0, c0, mask)) in enumerate(zip(footprints, masks, strict=True)):
        ring = resample(np.concatenate([fp, fp[:1]]), 0.25)
        z = terrain.height(ring[:, 0], ring[:, 1])
        zmin = float(z.min())
        if mask.any():
            win = terrain.heights_m[r0 : r0 + mask.shape[0], c0 : c0 + mask.shape[1]]
            zmin = min(zmin, float(win[mask > 0].min()))
        base[i] = zmin
    return base

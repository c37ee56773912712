"""Rasters of the town generator: a north-up grid for cv2 drawing and lookups, the placement
occupancy, and the finished surface that trees, poles and cars are checked against.

cv2 draws with ``CV_SHIFT`` fractional bits, so polygons keep sub-pixel corners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sibcl_fg.synth.styles import ROAD_CLASSES
from sibcl_fg.synth.world import CLASSES

OCC_RES_M = 0.5  # m, resolution of the placement occupancy raster
CV_SHIFT = 3  # cv2 sub-pixel bits
CV_SCALE = 1 << CV_SHIFT


class Grid:
    """A north-up raster over a square extent: cell (r, c) centre at (xmin + (c + .5) res, ...)."""

    def __init__(self, xmin: float, ymax: float, res: float, n: int) -> None:
        self.xmin, self.ymax, self.res, self.n = xmin, ymax, res, n

    def px(self, xy: np.ndarray) -> np.ndarray:
        """Continuous (col, row) of points, pixel centres at integers."""
        xy = np.asarray(xy, np.float64)
        return np.stack(
            [(xy[..., 0] - self.xmin) / self.res - 0.5, (self.ymax - xy[..., 1]) / self.res - 0.5],
            -1,
        )

    def ipts(self, xy: np.ndarray) -> np.ndarray:
        """cv2 fixed-point polygon vertices (-1, 1, 2) of points."""
        p = np.clip(self.px(xy) * CV_SCALE, -(2**28), 2**28)
        return np.round(p).astype(np.int32).reshape(-1, 1, 2)

    def fill(self, img: np.ndarray, polys: list[np.ndarray], val: int | float) -> None:
        """Fill polygons with ``val``."""
        if polys:
            cv2.fillPoly(img, [self.ipts(p) for p in polys], val, cv2.LINE_8, CV_SHIFT)

    def stroke(
        self,
        img: np.ndarray,
        polys: list[np.ndarray],
        val: int | float,
        width_m: float,
        closed: bool = False,
        simplify: bool = True,
        th_px: int | None = None,
    ) -> None:
        """Thick polylines (round caps) `width_m` wide (or exactly `th_px` pixels)."""
        if not polys:
            return
        th = th_px if th_px is not None else max(1, int(round(width_m / self.res)))
        pts = []
        for p in polys:
            q = self.px(p).astype(np.float32).reshape(-1, 1, 2)
            if simplify and len(q) > 2:
                q = cv2.approxPolyDP(q, 0.02 / self.res, closed)
            pts.append(np.round(q.astype(np.float64) * CV_SCALE).astype(np.int32))
        cv2.polylines(img, pts, closed, val, th, cv2.LINE_8, CV_SHIFT)

    def disc(self, img: np.ndarray, c: np.ndarray, radius_m: float, val: int | float) -> None:
        """Fill the disc of ``radius_m`` around ``c`` with ``val``."""
        p = self.ipts(c).reshape(2)
        cv2.circle(
            img,
            (int(p[0]), int(p[1])),
            int(round(radius_m / self.res * CV_SCALE)),
            val,
            -1,
            cv2.LINE_8,
            CV_SHIFT,
        )

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) of the cells holding points (clamped to the raster)."""
        xy = np.asarray(xy, np.float64)
        c = np.clip(np.floor((xy[..., 0] - self.xmin) / self.res), 0, self.n - 1).astype(np.int64)
        r = np.clip(np.floor((self.ymax - xy[..., 1]) / self.res), 0, self.n - 1).astype(np.int64)
        return r, c

    def lookup(self, img: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Values of ``img`` at points."""
        r, c = self.cells(xy)
        return img[r, c]


class Occupancy:
    """Coarse raster of taken ground (roads, sidewalks, lots, buildings) for placement."""

    def __init__(self, half: float, res: float = OCC_RES_M) -> None:
        n = int(math.ceil(2 * half / res))
        self.g = Grid(-half, half, res, n)
        self.img = np.zeros((n, n), np.uint8)

    def free(self, poly: np.ndarray) -> bool:
        """The polygon lies inside the raster on untaken cells only."""
        p = self.g.px(poly)
        c0, r0 = np.floor(p.min(0)).astype(int) - 1
        c1, r1 = np.ceil(p.max(0)).astype(int) + 2
        if c0 < 0 or r0 < 0 or c1 > self.g.n or r1 > self.g.n:
            return False
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        q = np.round((p - [c0, r0]) * CV_SCALE).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [q], 1, cv2.LINE_8, CV_SHIFT)
        return not np.any(self.img[r0:r1, c0:c1] & mask)

    def add(self, poly: np.ndarray, margin_m: float = 0.0) -> None:
        """Take the polygon and a ring of ``margin_m`` around it."""
        self.g.fill(self.img, [poly], 1)
        if margin_m > 0:
            self.g.stroke(self.img, [poly], 1, 2 * margin_m, closed=True, simplify=False)


@dataclass
class Surface:
    """The finished ground of a town, what objects placed last are checked against."""

    ground: np.ndarray  # (N, N) uint8 ground class raster
    grid: Grid  # its grid
    occ: Occupancy  # the placement raster (buildings, roads, lots)
    wall_dist: np.ndarray  # m, distance to the nearest building, on the occupancy grid
    ext: float  # m, half side of the town extent

    @staticmethod
    def build(
        ground: np.ndarray, grid: Grid, occ: Occupancy, footprints: list[np.ndarray], ext: float
    ) -> Surface:
        """The surface with the distance to the walls of ``footprints``."""
        bld_mask = np.zeros_like(occ.img)
        occ.g.fill(bld_mask, footprints, 1)
        bld_dist = (
            cv2.distanceTransform((1 - bld_mask).astype(np.uint8), cv2.DIST_L2, 5) * OCC_RES_M
        )
        return Surface(ground, grid, occ, bld_dist, ext)

    def ground_class(self, xy: np.ndarray) -> np.ndarray:
        """Ground class at points (..., 2)."""
        return self.grid.lookup(self.ground, xy)

    def wall_distance(self, xy: np.ndarray) -> np.ndarray:
        """m, distance from points (..., 2) to the nearest building."""
        return self.occ.g.lookup(self.wall_dist, xy)

    def clear_of_road(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """(M,) bool: a disc of ``radius`` around each point touches no road or curb class
        (checked at the centre and 8 rim points) and lies inside the extent."""
        road_ids = np.array([CLASSES[c] for c in ROAD_CLASSES], np.uint8)
        ok = np.ones(len(xy), bool)
        for dx, dy in (
            (0, 0),
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (0.7, 0.7),
            (-0.7, -0.7),
            (0.7, -0.7),
            (-0.7, 0.7),
        ):
            cls = self.grid.lookup(self.ground, xy + radius * np.array([dx, dy]))
            ok &= ~np.isin(cls, road_ids) & (cls != CLASSES["curb"])
        return ok & np.all(np.abs(xy) < self.ext - 1, axis=1)

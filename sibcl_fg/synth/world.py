"""The synthetic world's data model: what a generated town holds.

All coordinates are metres in the town's local ENU frame (x east, y north, z up), which is the
KITTI devkit's scaled-Mercator frame anchored at `TownConfig.origin_lat/lon/alt`
(`sibcl_fg.geometry.geodesy.LocalFrame`): in that frame the satellite projection is exactly
affine, so the satellite renderer and the OXTS writer share one geometry.

Rasters are north-up images over `Town.extent`: cell (row r, col c) has its centre at
x = xmin + (c + 0.5) * res, y = ymax - (r + 0.5) * res.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

GENERATOR_VERSION = "1"

TownStyle = Literal["downtown", "suburb", "rural"]
TOWN_STYLES: tuple[str, ...] = ("downtown", "suburb", "rural")

# Top-surface class ids, written to world.json and used by truth/{z}/{x}/{y}_class.png.
CLASSES: dict[str, int] = {
    "void": 0,
    "road": 1,
    "marking": 2,
    "crosswalk": 3,
    "sidewalk": 4,
    "curb": 5,
    "grass": 6,
    "parking": 7,
    "field": 8,
    "dirt": 9,
    "building": 10,
    "tree": 11,
    "trunk": 12,
    "pole": 13,
    "sign": 14,
    "car": 15,
}
GROUND_CLASSES = (
    "road",
    "marking",
    "crosswalk",
    "sidewalk",
    "curb",
    "grass",
    "parking",
    "field",
    "dirt",
)


@dataclass
class TownConfig:
    """What `generate_town` builds. Physical fields carry their unit."""

    style: TownStyle = "suburb"
    seed: int = 0
    size_m: float = 500.0  # m, side of the square town
    ground_res_m: float = 0.1  # m, ground class raster resolution
    terrain_res_m: float = 0.5  # m, terrain height raster resolution
    origin_lat: float = 49.015  # deg, WGS84 latitude of the local frame origin (town centre)
    origin_lon: float = 8.43  # deg
    origin_alt: float = 115.0  # m, altitude of the origin
    terrain_slope_m: float = 4.0  # m, amplitude of large-scale slopes over the town
    terrain_bump_m: float = 0.08  # m, amplitude of short bumps (5-15 m wavelength)
    # m, 1-sigma small-scale relief off the road (~1 m correlation); None: the style's
    # (synth.terrain.ROUGHNESS_M)
    terrain_rough_m: float | None = None
    curb_height_m: float = 0.15  # m, sidewalk height above the road
    # m, fields around the town core on each side (generate_town's extent is size_m + 2 margin_m
    # square), so that 250 m satellite patches around any drive pose stay inside the world
    margin_m: float = 150.0


@dataclass
class Terrain:
    """Ground height raster (curbs included) with bilinear lookup."""

    xmin: float
    ymax: float
    res_m: float
    heights_m: np.ndarray  # (H, W) float32, m, altitude in the local frame (z up)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear ground height (m) at local x, y (clamped at the border)."""
        h, w = self.heights_m.shape
        c = np.clip((np.asarray(x) - self.xmin) / self.res_m - 0.5, 0, w - 1.000001)
        r = np.clip((self.ymax - np.asarray(y)) / self.res_m - 0.5, 0, h - 1.000001)
        c0 = np.floor(c).astype(np.int64)
        r0 = np.floor(r).astype(np.int64)
        fc = c - c0
        fr = r - r0
        z = self.heights_m
        top = z[r0, c0] * (1 - fc) + z[r0, c0 + 1] * fc
        bot = z[r0 + 1, c0] * (1 - fc) + z[r0 + 1, c0 + 1] * fc
        return top * (1 - fr) + bot * fr


@dataclass
class RoadGraph:
    """Drivable network: nodes are intersections/ends, edges are centreline polylines."""

    nodes_xy: np.ndarray  # (K, 2) m
    edges: list[tuple[int, int]]  # node index pairs
    polylines: list[np.ndarray]  # per edge, (M, 2) m, from edges[i][0] to edges[i][1]
    widths_m: np.ndarray  # (E,) m, full carriageway width per edge


@dataclass
class Buildings:
    footprints: list[np.ndarray]  # per building, (P, 2) m, counter-clockwise polygon
    base_z_m: np.ndarray  # (B,) m, lowest terrain height under the footprint
    height_m: np.ndarray  # (B,) m, roof height above base (3..30)
    roof_style: np.ndarray  # (B,) int, roof texture id
    facade_style: np.ndarray  # (B,) int, facade texture id


@dataclass
class Trees:
    xy: np.ndarray  # (T, 2) m
    trunk_radius_m: np.ndarray  # (T,)
    trunk_height_m: np.ndarray  # (T,) m, canopy bottom above ground
    canopy_radius_m: np.ndarray  # (T,) m, horizontal semi-axis
    canopy_half_height_m: np.ndarray  # (T,) m, vertical semi-axis


@dataclass
class Poles:
    xy: np.ndarray  # (P, 2) m
    radius_m: np.ndarray  # (P,)
    height_m: np.ndarray  # (P,)
    sign: np.ndarray  # (P,) bool, a sign plate at the top
    sign_yaw: np.ndarray  # (P,) rad, plate normal heading


@dataclass
class Cars:
    xy: np.ndarray  # (C, 2) m, box centre on the ground
    yaw: np.ndarray  # (C,) rad, heading (0 = east, CCW)
    size_m: np.ndarray  # (C, 3) m, length, width, height
    colour: np.ndarray  # (C, 3) float32 RGB in [0, 1]


@dataclass
class MovingCars:
    """Cars driving along road polylines at constant speed, back and forth."""

    routes_xy: list[np.ndarray]  # per car, (M, 2) m, lane-offset polyline
    speed_mps: np.ndarray  # (C,) m/s
    phase_m: np.ndarray  # (C,) m, arc length at t = 0
    size_m: np.ndarray  # (C, 3) m, length, width, height
    colour: np.ndarray  # (C, 3) float32 RGB in [0, 1]

    def at(self, t_s: float) -> Cars:
        """The moving cars' boxes at time t_s (s) since the start of the world clock."""
        xy, yaw = [], []
        for route, v, s0 in zip(self.routes_xy, self.speed_mps, self.phase_m, strict=True):
            seg = np.diff(route, axis=0)
            seg_len = np.linalg.norm(seg, axis=1)
            arc = np.concatenate([[0.0], np.cumsum(seg_len)])
            total = arc[-1]
            # ping-pong along the route so that cars never leave the road network
            s = (s0 + v * t_s) % (2 * total)
            forward = s <= total
            s = s if forward else 2 * total - s
            i = int(np.clip(np.searchsorted(arc, s) - 1, 0, len(seg) - 1))
            f = (s - arc[i]) / max(seg_len[i], 1e-9)
            xy.append(route[i] + f * seg[i])
            heading = np.arctan2(seg[i, 1], seg[i, 0])
            yaw.append(heading if forward else heading + np.pi)
        n = len(xy)
        return Cars(
            xy=np.asarray(xy, dtype=np.float64).reshape(n, 2),
            yaw=np.asarray(yaw, dtype=np.float64),
            size_m=np.asarray(self.size_m, dtype=np.float64).reshape(n, 3),
            colour=np.asarray(self.colour, dtype=np.float32).reshape(n, 3),
        )


@dataclass
class Town:
    """A generated town: rasters, vector objects and the road graph."""

    config: TownConfig
    extent: tuple[float, float, float, float]  # m, (xmin, ymin, xmax, ymax)
    ground_class: np.ndarray  # (H, W) uint8 CLASSES ids of the ground surface
    terrain: Terrain
    roads: RoadGraph
    buildings: Buildings
    trees: Trees
    poles: Poles
    parked_cars: Cars  # present when the drives were recorded
    satellite_cars: Cars  # present when the satellite image was taken (a different set)
    moving_cars: MovingCars  # traffic during the drives (absent from the satellite)
    extras: dict = field(default_factory=dict)

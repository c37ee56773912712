"""A tiny hand-made town (120 m square, one crossing) for fast tests of the sensors and export.

It has every object kind of the data model: roads with markings and a crosswalk, sidewalks
raised by a curb, grass, a parking lot, two buildings, trees, poles with a sign, parked and
moving cars, and gently sloped, bumpy terrain.
"""

from __future__ import annotations

import cv2
import numpy as np

from sibcl_fg.data.calib import IMU_HEIGHT_M
from sibcl_fg.synth.world import (
    CLASSES,
    Buildings,
    Cars,
    MovingCars,
    Poles,
    RoadGraph,
    Terrain,
    Town,
    TownConfig,
    Trees,
)

ROAD_W_M = 8.0  # m, both streets
WALK_W_M = 3.0  # m, sidewalks on each side


def _to_px(xy: np.ndarray, xmin: float, ymax: float, res: float) -> np.ndarray:
    """Local metres -> raster (col, row) as int32 for cv2 drawing."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([(xy[..., 0] - xmin) / res - 0.5, (ymax - xy[..., 1]) / res - 0.5], -1)


def _rect(cx: float, cy: float, w: float, h: float, yaw: float = 0.0) -> np.ndarray:
    """Corners (4, 2) of a ``w`` x ``h`` rectangle centred on (cx, cy), turned by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return corners @ np.array([[c, s], [-s, c]]) + [cx, cy]


class _Canvas:
    """The ground class raster of a square town centred on the origin, drawn polygon by
    polygon."""

    def __init__(self, size_m: float, res: float) -> None:
        self.half, self.res = size_m / 2, res
        n = int(round(size_m / res))
        self.ground = np.full((n, n), CLASSES["grass"], np.uint8)

    def draw(self, poly_xy: np.ndarray, cls: str) -> None:
        """Fill a polygon with class ``cls``."""
        pts = np.round(_to_px(poly_xy, -self.half, self.half, self.res)).astype(np.int32)
        cv2.fillPoly(self.ground, [pts], CLASSES[cls])


def tiny_town(seed: int = 0, size_m: float = 120.0, ground_res_m: float = 0.1) -> Town:
    """A deterministic 120 m test town centred on the local origin."""
    rng = np.random.default_rng(seed)
    cfg = TownConfig(style="suburb", seed=seed, size_m=size_m, ground_res_m=ground_res_m)
    half = size_m / 2
    canvas = _Canvas(size_m, ground_res_m)
    _draw_streets(canvas, size_m)
    terrain = _terrain(cfg, canvas.ground)  # before the buildings: raised as the grass
    buildings = _buildings(canvas, terrain)
    parked, sat = _parked_cars(rng)
    return Town(
        config=cfg,
        extent=(-half, -half, half, half),
        ground_class=canvas.ground,
        terrain=terrain,
        roads=_roads(half),
        buildings=buildings,
        trees=_trees(),
        poles=_poles(),
        parked_cars=parked,
        satellite_cars=sat,
        moving_cars=_moving_cars(half),
    )


def _draw_streets(canvas: _Canvas, size_m: float) -> None:
    """An east-west and a north-south street with sidewalks and curbs, dashed centre lines,
    a crosswalk on the east arm and a parking lot."""
    half, road_w, walk_w = canvas.half, ROAD_W_M, WALK_W_M
    # sidewalks (with curbs) then roads
    for vertical in (False, True):
        w_all = road_w + 2 * walk_w
        r = _rect(0, 0, size_m, w_all) if not vertical else _rect(0, 0, w_all, size_m)
        canvas.draw(r, "sidewalk")
    for cls, width in (("curb", road_w + 0.6), ("road", road_w)):
        canvas.draw(_rect(0, 0, size_m, width), cls)
        canvas.draw(_rect(0, 0, width, size_m), cls)
    for x0 in np.arange(-half, half, 6.0):
        if abs(x0 + 1.5) > road_w / 2 + 1:
            canvas.draw(_rect(x0 + 1.5, 0, 3.0, 0.15), "marking")
            canvas.draw(_rect(0, x0 + 1.5, 0.15, 3.0), "marking")
    for k in range(6):
        canvas.draw(_rect(9.0, -road_w / 2 + 0.7 + k * 1.3, 3.0, 0.6), "crosswalk")
    canvas.draw(_rect(-35, 25, 30, 18), "parking")


def _terrain(cfg: TownConfig, ground: np.ndarray) -> Terrain:
    """A slope, bumps and the curb step on sidewalks, grass and parking."""
    size_m = cfg.size_m
    xmin, ymax = -size_m / 2, size_m / 2
    t_res = cfg.terrain_res_m
    m = int(round(size_m / t_res))
    tx = xmin + (np.arange(m) + 0.5) * t_res
    ty = ymax - (np.arange(m) + 0.5) * t_res
    gx, gy = np.meshgrid(tx, ty)
    heights = 0.01 * gx + 0.006 * gy + 0.06 * np.sin(gx / 3.1) * np.cos(gy / 4.3)
    cls_small = cv2.resize(ground, (m, m), interpolation=cv2.INTER_NEAREST)
    raised = np.isin(cls_small, [CLASSES["sidewalk"], CLASSES["grass"], CLASSES["parking"]])
    heights = heights + cfg.curb_height_m * raised
    return Terrain(xmin=xmin, ymax=ymax, res_m=t_res, heights_m=heights.astype(np.float32))


def _roads(half: float) -> RoadGraph:
    """The crossing: four edges from the edges of the town to the centre node."""
    return RoadGraph(
        nodes_xy=np.array([[-half, 0], [0, 0], [half, 0], [0, -half], [0, half]], float),
        edges=[(0, 1), (1, 2), (3, 1), (1, 4)],
        polylines=[
            np.linspace([-half, 0], [0, 0], 61),
            np.linspace([0, 0], [half, 0], 61),
            np.linspace([0, -half], [0, 0], 61),
            np.linspace([0, 0], [0, half], 61),
        ],
        widths_m=np.full(4, ROAD_W_M),
    )


def _buildings(canvas: _Canvas, terrain: Terrain) -> Buildings:
    """Two buildings on paved ground, standing on the lowest terrain under their corners."""
    footprints = [_rect(30, 30, 20, 14, 0.0), _rect(-30, -32, 16, 22, 0.1)]
    for fp in footprints:
        canvas.draw(fp, "sidewalk")  # paved ground under the building (it is a 3D prism)
    base = np.array([terrain.height(fp[:, 0], fp[:, 1]).min() for fp in footprints])
    return Buildings(
        footprints=[fp[::1] for fp in footprints],
        base_z_m=base,
        height_m=np.array([12.0, 6.0]),
        roof_style=np.array([0, 1]),
        facade_style=np.array([0, 1]),
    )


def _trees() -> Trees:
    """Four trees off the streets."""
    return Trees(
        xy=np.array([[15.0, 12.0], [-15.0, 12.0], [20.0, -14.0], [-45.0, -10.0]]),
        trunk_radius_m=np.array([0.2, 0.25, 0.2, 0.3]),
        trunk_height_m=np.array([2.5, 3.0, 2.2, 3.5]),
        canopy_radius_m=np.array([3.0, 3.5, 2.5, 4.0]),
        canopy_half_height_m=np.array([2.5, 3.0, 2.0, 3.0]),
    )


def _poles() -> Poles:
    """Two street lights at the crossing and a sign post facing west."""
    return Poles(
        xy=np.array([[6.5, 6.5], [-6.5, -6.5], [25.0, 6.5]]),
        radius_m=np.array([0.1, 0.1, 0.08]),
        height_m=np.array([7.0, 7.0, 3.0]),
        sign=np.array([False, False, True]),
        sign_yaw=np.array([0.0, 0.0, np.pi]),
    )


def _parked_cars(rng: np.random.Generator) -> tuple[Cars, Cars]:
    """(the drives' parked cars, the satellite's): colours drawn parked first."""
    car_size = np.array([[4.5, 1.8, 1.5], [4.2, 1.7, 1.45], [4.8, 1.9, 1.6]])
    parked = Cars(
        xy=np.array([[-20.0, -3.0], [-40.0, 25.0], [30.0, 3.0]]),
        yaw=np.array([0.0, np.pi / 2, np.pi]),
        size_m=car_size,
        colour=rng.uniform(0.1, 0.9, (3, 3)).astype(np.float32),
    )
    # the satellite saw one of those cars, missed one, and a car that was gone at drive time
    sat = Cars(
        xy=np.array([[-20.0, -3.0], [-30.0, 22.0]]),
        yaw=np.array([0.0, np.pi / 2]),
        size_m=car_size[:2],
        colour=rng.uniform(0.1, 0.9, (2, 3)).astype(np.float32),
    )
    return parked, sat


def _moving_cars(half: float) -> MovingCars:
    """One car driving north on the north-south street."""
    return MovingCars(
        routes_xy=[np.array([[2.0, -half + 5], [2.0, half - 5]])],
        speed_mps=np.array([8.0]),
        phase_m=np.array([10.0]),
        size_m=np.array([[4.5, 1.8, 1.5]]),
        colour=np.array([[0.8, 0.1, 0.1]], np.float32),
    )


def level_vehicle_pose(town: Town, x: float, y: float, yaw: float) -> np.ndarray:
    """T_imu2enu (4, 4) of a level vehicle at (x, y) heading `yaw` (rad), IMU 0.93 m above the
    terrain (KITTI mounting): a simple stand-in for a drive's pose in sensor tests."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, float(town.terrain.height(x, y)) + IMU_HEIGHT_M]
    return T


class StraightDrive:
    """A drive-like stand-in for tests: constant speed along a heading on the terrain, IMU
    0.93 m above the road, frames at 10 Hz from `t0` (s); the interface of `drives.Drive`
    that the exporters use (timestamps_s, T_imu2enu, speed_mps, pose_at, *_at)."""

    def __init__(
        self,
        town: Town,
        x0: float,
        y0: float,
        yaw: float,
        speed: float,
        t0: float,
        n: int,
        name: str = "straight",
    ) -> None:
        self.town, self.name = town, name
        self.p0, self.yaw, self.speed, self.t0 = np.array([x0, y0]), yaw, speed, t0
        self.timestamps_s = t0 + 0.1 * np.arange(n)
        self.T_imu2enu = self.pose_at(self.timestamps_s)
        self.speed_mps = np.full(n, speed)

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        d = np.array([np.cos(self.yaw), np.sin(self.yaw)])
        xy = self.p0 + (t - self.t0)[:, None] * self.speed * d
        T = np.tile(np.eye(4), (len(t), 1, 1))
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        T[:, :2, :2] = [[c, -s], [s, c]]
        T[:, :2, 3] = xy
        T[:, 2, 3] = self.town.terrain.height(xy[:, 0], xy[:, 1]) + IMU_HEIGHT_M
        return T

    def velocity_at(self, t: np.ndarray) -> np.ndarray:
        v = self.speed * np.array([np.cos(self.yaw), np.sin(self.yaw), 0.0])
        return np.tile(v, (len(np.atleast_1d(t)), 1))

    def acceleration_at(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((len(np.atleast_1d(t)), 3))

    def angular_rate_at(self, t: np.ndarray) -> np.ndarray:
        return np.zeros((len(np.atleast_1d(t)), 3))

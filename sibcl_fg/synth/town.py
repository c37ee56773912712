"""Procedural towns: `generate_town(TownConfig) -> Town`, deterministic from (style, seed).

Three styles share one pipeline; each step has its module:

1. **Streets** (`streets.py`) as dense polylines (style specific): `downtown` is a slightly
   rotated grid of 60-110 m blocks with one or two curved avenues; `suburb` a perturbed grid
   with crescents (half-ellipse loops) and cul-de-sacs; `rural` a few long roads with filleted
   bends, one crossing and one or two connecting lanes (so that drives have loops).
2. **Planarisation** (`roads.py`): street crossings become graph nodes (`RoadGraph`), streets
   are split into edges sampled every <= 1 m; short dead-end stubs are pruned.
3. **Placement** on a 0.5 m occupancy raster (`blocks.py`, `buildings.py`): parking lots, then
   buildings along the street frontages, then infill buildings (never on road, sidewalk or
   parking, never overlapping).
4. **Ground class raster** (`ground.py`) drawn with cv2 (land use, sidewalks, curbs, roads,
   markings, crosswalks, parking stalls) at `cfg.ground_res_m` over `Town.extent`, which is
   the core (`cfg.size_m` square centred on the origin) plus `cfg.margin_m` of fields on each
   side.
5. **Terrain** (`terrain.py`) at `cfg.terrain_res_m`: large-scale slopes, 5-15 m bumps, road
   surfaces smoothed across their width with a slight crown, everything off the road raised by
   the curb height (styles with curbs), ground flattened under each building.
6. **Objects** checked against the rasters: trees (`vegetation.py`, never on the road), poles
   and sign posts at the sidewalk edge (`furniture.py`), parked cars in the outer 2 m of
   streets with parking lanes and in parking lots, a different set of satellite cars, and
   moving traffic (`cars.py`).

All steps draw from one random stream in the order `generate_town` runs them.

Street cross-section (streets with curbs): road | curb (0.3 m) | sidewalk | frontage.
Streets with parking lanes are >= 10.5 m wide, so that a vehicle driving 2 m right of the
centre line (half width 0.9 m) clears the parked cars (inner side 2 m from the road edge).
The per-edge cross-section is in `Town.extras` (`edge_sidewalk_m`, `edge_curb_m`,
`edge_parking`), with `core_half_m` (half side of the town core, m).
"""

from __future__ import annotations

import numpy as np

from sibcl_fg.synth.blocks import place_parking_lots, street_occupancy
from sibcl_fg.synth.buildings import place_buildings
from sibcl_fg.synth.cars import make_moving, make_parked, satellite_cars
from sibcl_fg.synth.furniture import make_poles
from sibcl_fg.synth.geom2d import arc_lengths, signed_area
from sibcl_fg.synth.ground import paint_ground
from sibcl_fg.synth.raster import OCC_RES_M, Surface
from sibcl_fg.synth.roads import build_street_net, edge_clearances_m, lane_polyline, node_degrees
from sibcl_fg.synth.styles import (
    CURB_WIDTH_M,
    LANE_OFFSET_M,
    PARKING_LANE_M,
    ROAD_CLASSES,
    town_context,
)
from sibcl_fg.synth.terrain import make_terrain, settle_buildings
from sibcl_fg.synth.vegetation import make_trees
from sibcl_fg.synth.world import CLASSES, Buildings, Town, TownConfig

__all__ = [
    "CURB_WIDTH_M",
    "LANE_OFFSET_M",
    "OCC_RES_M",
    "PARKING_LANE_M",
    "ROAD_CLASSES",
    "edge_clearances_m",
    "generate_town",
    "lane_polyline",
    "node_degrees",
    "town_summary",
]


def generate_town(cfg: TownConfig) -> Town:
    """A procedural town of `cfg.style`, deterministic from (style, seed)."""
    ctx = town_context(cfg)
    rng, st, half, ext = ctx.rng, ctx.style, ctx.half, ctx.ext
    net = build_street_net(ctx)
    occ = street_occupancy(net, ext)
    lots = place_parking_lots(ctx, net, occ)
    site = place_buildings(ctx, net, occ)
    ground, g, parcels = paint_ground(ctx, net, lots, site)
    terrain = make_terrain(cfg, rng, ext, ground, g, st.curbs)
    base = settle_buildings(terrain, site.footprints)
    surface = Surface.build(ground, g, occ, site.footprints, ext)
    trees = make_trees(ctx, net, site, parcels, surface)
    poles = make_poles(rng, st, net, surface)
    parked, spare = make_parked(rng, st, net, lots, site.farms, ground, g)
    sat = satellite_cars(rng, parked, spare)
    moving = make_moving(rng, st, net.roads, net.arcs, ext)
    nb = len(site.footprints)
    buildings = Buildings(
        footprints=site.footprints,
        base_z_m=base,
        height_m=np.asarray(site.heights, np.float64).reshape(nb),
        roof_style=rng.integers(0, 4, nb),
        facade_style=rng.integers(0, 4, nb),
    )
    extras = {
        "core_half_m": half,
        "grid_angle_rad": float(net.angle),
        "edge_sidewalk_m": net.sidewalk,
        "edge_curb_m": net.curb,
        "edge_parking": net.parking,
        "parking_lots": [lot.poly for lot in lots],
    }
    return Town(
        config=cfg,
        extent=(-ext, -ext, ext, ext),
        ground_class=ground,
        terrain=terrain,
        roads=net.roads,
        buildings=buildings,
        trees=trees,
        poles=poles,
        parked_cars=parked,
        satellite_cars=sat,
        moving_cars=moving,
        extras=extras,
    )


def town_summary(town: Town) -> dict:
    """JSON-ready counts and measures of a town (for world.json)."""
    roads = town.roads
    deg = node_degrees(roads)
    fp_area = float(sum(abs(signed_area(f)) for f in town.buildings.footprints))
    hist = np.bincount(town.ground_class.ravel(), minlength=max(CLASSES.values()) + 1)
    total = float(hist.sum())
    half = float(town.extras.get("core_half_m", town.config.size_m / 2))
    return {
        "style": town.config.style,
        "seed": int(town.config.seed),
        "extent_m": [float(v) for v in town.extent],
        "core_half_m": half,
        "n_road_nodes": int(len(roads.nodes_xy)),
        "n_road_edges": int(len(roads.edges)),
        "n_intersections": int(np.sum(deg >= 3)),
        "road_length_m": float(sum(arc_lengths(p)[-1] for p in roads.polylines)),
        "n_buildings": int(len(town.buildings.footprints)),
        "building_area_m2": fp_area,
        "building_coverage_core": fp_area / (2 * half) ** 2,
        "mean_building_height_m": float(np.mean(town.buildings.height_m))
        if len(town.buildings.height_m)
        else 0.0,
        "n_trees": int(len(town.trees.xy)),
        "n_poles": int(len(town.poles.xy)),
        "n_signs": int(np.sum(town.poles.sign)),
        "n_parked_cars": int(len(town.parked_cars.xy)),
        "n_satellite_cars": int(len(town.satellite_cars.xy)),
        "n_moving_cars": int(len(town.moving_cars.routes_xy)),
        "class_fraction": {
            name: float(hist[i] / total) for name, i in CLASSES.items() if hist[i] > 0
        },
    }

"""Procedural towns: determinism, style character, and the placement rules of the generator."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from sibcl_fg.synth.town import (
    CURB_WIDTH_M,
    LANE_OFFSET_M,
    PARKING_LANE_M,
    ROAD_CLASSES,
    generate_town,
    node_degrees,
    town_summary,
)
from sibcl_fg.synth.world import CLASSES, TOWN_STYLES, Town, TownConfig

SEED = 1
SMALL = {"size_m": 200.0, "margin_m": 40.0, "ground_res_m": 0.2}
ROAD_IDS = [CLASSES[c] for c in ROAD_CLASSES]
EGO_HALF_WIDTH_M = 0.9


@pytest.fixture(scope="module")
def towns() -> dict[str, Town]:
    return {s: generate_town(TownConfig(style=s, seed=SEED, **SMALL)) for s in TOWN_STYLES}


def _cells(town: Town, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xmin, _, _, ymax = town.extent
    res = town.config.ground_res_m
    n = town.ground_class.shape[0]
    c = np.clip(np.floor((xy[..., 0] - xmin) / res), 0, n - 1).astype(int)
    r = np.clip(np.floor((ymax - xy[..., 1]) / res), 0, n - 1).astype(int)
    return r, c


def _cls(town: Town, xy: np.ndarray) -> np.ndarray:
    r, c = _cells(town, np.asarray(xy, float))
    return town.ground_class[r, c]


def _px(town: Town, xy: np.ndarray) -> np.ndarray:
    xmin, _, _, ymax = town.extent
    res = town.config.ground_res_m
    p = np.stack([(xy[:, 0] - xmin) / res - 0.5, (ymax - xy[:, 1]) / res - 0.5], -1)
    return np.round(p * 8).astype(np.int32).reshape(-1, 1, 2)


def _arrays(town: Town) -> list[np.ndarray]:
    out = [town.ground_class, town.terrain.heights_m, town.roads.nodes_xy, town.roads.widths_m]
    out += list(town.roads.polylines) + list(town.buildings.footprints)
    out += [town.buildings.height_m, town.buildings.base_z_m, town.trees.xy, town.poles.xy]
    out += [town.parked_cars.xy, town.satellite_cars.xy, town.moving_cars.speed_mps]
    out += list(town.moving_cars.routes_xy)
    return out


def _heading_change_within(poly: np.ndarray, window_m: float = 60.0, chord: int = 5) -> float:
    """Largest heading change (deg) between 5 m chords at most window_m apart along poly."""
    if len(poly) < 2 * chord + 2:
        return 0.0
    d = poly[chord:] - poly[:-chord]
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    a = arc[: len(h)]
    j = np.searchsorted(a, a + window_m - chord, side="right") - 1
    best = 0.0
    for i in range(len(h)):
        seg = h[i : j[i] + 1]
        best = max(best, float(np.max(np.abs(seg - h[i]))))
    return math.degrees(best)


# ---------------------------------------------------------------------------------- basics
@pytest.mark.parametrize("style", TOWN_STYLES)
def test_deterministic_from_style_and_seed(style: str, towns: dict[str, Town]) -> None:
    a = towns[style]
    b = generate_town(TownConfig(style=style, seed=SEED, **SMALL))
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        np.testing.assert_array_equal(x, y)
    c = generate_town(TownConfig(style=style, seed=SEED + 1, **SMALL))
    assert a.ground_class.shape == c.ground_class.shape
    assert np.mean(a.ground_class != c.ground_class) > 0.05
    assert not np.array_equal(a.roads.nodes_xy[:3], c.roads.nodes_xy[:3])


@pytest.mark.parametrize("style", TOWN_STYLES)
def test_extent_rasters_and_graph(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    ext = SMALL["size_m"] / 2 + SMALL["margin_m"]
    assert town.extent == (-ext, -ext, ext, ext)
    n = round(2 * ext / SMALL["ground_res_m"])
    assert town.ground_class.shape == (n, n) and town.ground_class.dtype == np.uint8
    m = round(2 * ext / town.config.terrain_res_m)
    assert town.terrain.heights_m.shape == (m, m)
    assert set(np.unique(town.ground_class)) <= {CLASSES[c] for c in CLASSES}
    roads = town.roads
    assert len(roads.edges) == len(roads.polylines) == len(roads.widths_m)
    for (a, b), p in zip(roads.edges, roads.polylines, strict=True):
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert seg.max() <= 1.0 + 1e-9 and seg.min() > 0.05
        np.testing.assert_allclose(p[0], roads.nodes_xy[a])
        np.testing.assert_allclose(p[-1], roads.nodes_xy[b])
    json.dumps(town_summary(town))


@pytest.mark.parametrize("style", TOWN_STYLES)
def test_intersections_and_curved_streets(style: str, towns: dict[str, Town]) -> None:
    roads = towns[style].roads
    assert np.sum(node_degrees(roads) >= 3) >= 1
    assert max(_heading_change_within(p) for p in roads.polylines) > 30.0
    # and straight streets too
    if style != "suburb":  # suburb streets are all gently curved
        straight = [p for p in roads.polylines if len(p) > 60 and _heading_change_within(p) < 8]
        assert straight


def test_styles_have_their_character(towns: dict[str, Town]) -> None:
    s = {k: town_summary(t) for k, t in towns.items()}
    cov = {k: v["building_coverage_core"] for k, v in s.items()}
    hgt = {k: v["mean_building_height_m"] for k, v in s.items()}
    assert cov["downtown"] > cov["suburb"] > cov["rural"] > 0
    assert hgt["downtown"] > hgt["suburb"] > hgt["rural"]
    assert s["suburb"]["n_trees"] > 2 * s["downtown"]["n_trees"]
    assert s["downtown"]["n_poles"] > s["suburb"]["n_poles"] > s["rural"]["n_poles"]
    assert s["downtown"]["n_parked_cars"] > s["suburb"]["n_parked_cars"] > 0
    assert s["rural"]["n_buildings"] <= 12
    frac = {k: v["class_fraction"] for k, v in s.items()}
    assert frac["rural"].get("field", 0) > 0.3
    assert frac["downtown"]["parking"] > 0 and frac["suburb"]["grass"] > 0.3
    for t in towns.values():
        h = t.buildings.height_m
        assert h.min() >= 3.0 and h.max() <= 30.0
    dt = towns["downtown"].buildings.height_m
    assert dt.min() >= 10.0
    sub = towns["suburb"].buildings.height_m
    assert sub.max() <= 9.0


@pytest.mark.parametrize("style", ["downtown", "suburb"])
def test_ground_has_every_street_surface(style: str, towns: dict[str, Town]) -> None:
    g = towns[style].ground_class
    for c in ("road", "marking", "crosswalk", "sidewalk", "curb", "grass", "parking"):
        assert np.any(g == CLASSES[c]), c


def test_curbs_separate_road_and_sidewalk(towns: dict[str, Town]) -> None:
    town = towns["suburb"]
    roads = town.roads
    sw = town.extras["edge_sidewalk_m"]
    for e, p in enumerate(roads.polylines):
        if sw[e] == 0 or len(p) < 40:
            continue
        mid = p[len(p) // 2]
        t = p[len(p) // 2 + 1] - p[len(p) // 2 - 1]
        t /= np.linalg.norm(t)
        n = np.array([-t[1], t[0]])
        w = roads.widths_m[e]
        for side in (-1.0, 1.0):
            lat = np.arange(0.0, w / 2 + CURB_WIDTH_M + 1.5, 0.02)
            cls = _cls(town, mid + side * lat[:, None] * n)
            cls = cls[cls != CLASSES["marking"]]
            runs = [int(c) for i, c in enumerate(cls) if i == 0 or c != cls[i - 1]]
            assert runs == [CLASSES["road"], CLASSES["curb"], CLASSES["sidewalk"]]
            curb_w = np.sum(cls == CLASSES["curb"]) * 0.02
            assert 0.1 < curb_w <= CURB_WIDTH_M + 2 * SMALL["ground_res_m"] + 0.05


# ---------------------------------------------------------------------------------- buildings
def _corridors(town: Town) -> np.ndarray:
    """Raster of road + curb + sidewalk of every street (less 1 px of rasterisation slack)."""
    out = np.zeros_like(town.ground_class)
    res = town.config.ground_res_m
    ex = town.extras
    for e, p in enumerate(town.roads.polylines):
        w = town.roads.widths_m[e] + 2 * (ex["edge_curb_m"][e] + ex["edge_sidewalk_m"][e] - res)
        cv2.polylines(out, [_px(town, p)], False, 1, max(1, int(round(w / res))), cv2.LINE_8, 3)
    return out


@pytest.mark.parametrize("style", TOWN_STYLES)
def test_buildings_off_streets_and_not_overlapping(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    b = town.buildings
    assert len(b.footprints) == len(b.height_m) == len(b.base_z_m) == len(b.roof_style)
    count = np.zeros(town.ground_class.shape, np.int32)
    corr = _corridors(town)
    forbidden = np.isin(town.ground_class, ROAD_IDS + [CLASSES["curb"], CLASSES["parking"]])
    half = town.config.size_m / 2
    for fp in b.footprints:
        x, y = fp[:, 0], fp[:, 1]
        assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0  # counter-clockwise
        mask = np.zeros(town.ground_class.shape, np.uint8)
        cv2.fillPoly(mask, [_px(town, fp)], 1, cv2.LINE_8, 3)
        m = mask > 0
        assert m.any()
        count += mask
        assert not np.any(forbidden & m)
        assert not np.any((corr > 0) & m)
        if style != "rural":
            assert np.all(np.abs(fp) <= half + 1e-6)
    assert count.max() <= 1


def test_building_base_is_lowest_ground(towns: dict[str, Town]) -> None:
    town = towns["downtown"]
    rng = np.random.default_rng(0)
    for fp, z0 in zip(town.buildings.footprints, town.buildings.base_z_m, strict=True):
        lo, hi = fp.min(0), fp.max(0)
        p = rng.uniform(lo, hi, (400, 2))
        ok = np.array(
            [
                cv2.pointPolygonTest(fp.astype(np.float32), (float(a), float(c)), False) > 0
                for a, c in p
            ]
        )
        z = town.terrain.height(p[ok, 0], p[ok, 1])
        assert np.all(z >= z0 - 1e-3)
        assert abs(z.min() - z0) < 0.02


# ---------------------------------------------------------------------------------- objects
@pytest.mark.parametrize("style", TOWN_STYLES)
def test_trees_never_on_road(style: str, towns: dict[str, Town]) -> None:
    tr = towns[style].trees
    assert len(tr.xy) > 0
    cls = _cls(towns[style], tr.xy)
    assert not np.any(np.isin(cls, ROAD_IDS + [CLASSES["curb"]]))
    assert np.all(np.isin(cls, [CLASSES[c] for c in ("grass", "sidewalk", "field", "dirt")]))
    assert np.all(tr.trunk_height_m > 1.0) and np.all(tr.canopy_radius_m > tr.trunk_radius_m)


def test_trees_line_the_suburb_streets(towns: dict[str, Town]) -> None:
    town = towns["suburb"]
    pts = np.concatenate(town.roads.polylines)
    d = np.min(np.linalg.norm(town.trees.xy[:, None] - pts[None, ::2], axis=-1), axis=1)
    assert np.mean(d < 12.0) > 0.3  # street trees
    assert np.mean(d > 15.0) > 0.1  # garden trees


@pytest.mark.parametrize("style", TOWN_STYLES)
def test_poles_at_the_sidewalk_edge(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    po = town.poles
    assert len(po.xy) > 0 and np.any(po.sign)
    assert not np.any(np.isin(_cls(town, po.xy), ROAD_IDS + [CLASSES["curb"]]))
    lights = ~po.sign
    assert np.all((po.height_m[lights] >= 6.0) & (po.height_m[lights] <= 9.0))
    assert np.all((po.height_m[po.sign] >= 2.3) & (po.height_m[po.sign] <= 3.3))
    pts = np.concatenate(town.roads.polylines)
    d = np.min(np.linalg.norm(po.xy[:, None] - pts[None], axis=-1), axis=1)
    wmax = town.roads.widths_m.max()
    assert np.all(d < wmax / 2 + 3.5)  # next to a street


@pytest.mark.parametrize("style", ["downtown", "suburb"])
def test_parked_cars_in_the_kerb_lane(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    cars = town.parked_cars
    on_street = np.isin(_cls(town, cars.xy), ROAD_IDS)
    assert on_street.sum() > 10
    polys = town.roads.polylines
    for xy, yaw, size in zip(
        cars.xy[on_street], cars.yaw[on_street], cars.size_m[on_street], strict=True
    ):
        best = (np.inf, 0, 0)
        for e, p in enumerate(polys):
            d = np.linalg.norm(p - xy, axis=1)
            i = int(np.argmin(d))
            if d[i] < best[0]:
                best = (d[i], e, i)
        dist, e, i = best
        p = polys[e]
        t = p[min(i + 1, len(p) - 1)] - p[max(i - 1, 0)]
        t /= np.linalg.norm(t)
        w = town.roads.widths_m[e]
        r = xy - p[i]
        lat = abs(float(t[0] * r[1] - t[1] * r[0]))
        assert lat + size[1] / 2 <= w / 2 + 0.05  # inside the road
        assert lat - size[1] / 2 >= w / 2 - PARKING_LANE_M - 0.05  # in its outer 2 m
        assert lat - size[1] / 2 >= LANE_OFFSET_M + EGO_HALF_WIDTH_M  # clear of the lane
        assert abs(math.sin(yaw - math.atan2(t[1], t[0]))) < 0.1  # aligned with the street
        c, s = math.cos(yaw), math.sin(yaw)
        for fx, fy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            dx, dy = fx * size[0] / 2, fy * size[1] / 2
            corner = xy + [c * dx - s * dy, s * dx + c * dy]
            assert _cls(town, corner[None])[0] in ROAD_IDS
    lots = np.isin(_cls(town, cars.xy), [CLASSES["parking"], CLASSES["marking"]]) & ~on_street
    if style == "downtown":
        assert lots.sum() > 5


@pytest.mark.parametrize("style", ["downtown", "suburb"])
def test_satellite_cars_are_a_different_set(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    p, s = town.parked_cars.xy, town.satellite_cars.xy
    d = np.linalg.norm(p[:, None] - s[None], axis=-1)
    same = np.min(d, axis=1) < 1e-9
    moved = (np.min(d, axis=1) > 1.0) & (np.min(d, axis=1) < 4.5)
    assert 0.3 < same.mean() < 0.7
    assert moved.any()
    gone = np.min(d, axis=1) > 6.0
    new = np.min(d, axis=0) > 6.0
    assert gone.sum() > 0 and new.sum() > 0


@pytest.mark.parametrize("style", TOWN_STYLES)
def test_moving_cars_drive_on_the_road(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    mc = town.moving_cars
    assert 5 <= len(mc.routes_xy) <= 20
    assert np.all((mc.speed_mps >= 5.0) & (mc.speed_mps <= 12.0))
    for r in mc.routes_xy:
        assert np.mean(np.isin(_cls(town, r), ROAD_IDS)) > 0.97
    boxes = mc.at(12.3)
    assert len(boxes.xy) == len(mc.routes_xy)
    assert np.mean(np.isin(_cls(town, boxes.xy), ROAD_IDS)) > 0.8


# ---------------------------------------------------------------------------------- terrain
@pytest.mark.parametrize("style", ["suburb", "rural"])
def test_terrain_slopes_bumps_smooth_roads_and_curbs(style: str, towns: dict[str, Town]) -> None:
    town = towns[style]
    cfg = town.config
    h = town.terrain.heights_m
    assert np.ptp(h) > 0.5 * cfg.terrain_slope_m  # large-scale slopes
    # short bumps off the road: residual of a 6 m box filter
    off = ~np.isin(
        cv2.resize(town.ground_class, h.shape[::-1], interpolation=cv2.INTER_NEAREST), ROAD_IDS
    )
    resid = h - cv2.blur(h, (13, 13))
    assert 0.01 < np.std(resid[off]) < 3 * cfg.terrain_bump_m
    # roads are smooth across their width, and the sidewalk/verge sits a curb higher
    roads = town.roads
    steps, across = [], []
    for e, p in enumerate(roads.polylines):
        if len(p) < 40:
            continue
        w = roads.widths_m[e]
        for i in range(10, len(p) - 10, 7):
            t = p[i + 1] - p[i - 1]
            t /= np.linalg.norm(t)
            n = np.array([-t[1], t[0]])
            lat = np.array([-w / 2 + 1.0, 0.0, w / 2 - 1.0])
            q = p[i] + lat[:, None] * n
            if not np.all(np.isin(_cls(town, q), ROAD_IDS)):
                continue
            z = town.terrain.height(q[:, 0], q[:, 1])
            across.append(abs(z[0] + z[2] - 2 * z[1]))
            out = p[i] + (w / 2 + 1.5) * n
            edge = p[i] + (w / 2 - 0.6) * n
            if _cls(town, out[None])[0] not in ROAD_IDS + [CLASSES["curb"]]:
                zz = town.terrain.height(np.array([out[0], edge[0]]), np.array([out[1], edge[1]]))
                steps.append(float(zz[0] - zz[1]))
    across = np.asarray(across)
    assert len(across) > 20 and np.percentile(across, 95) < 0.1
    steps = np.asarray(steps)
    if style == "suburb":
        assert abs(np.median(steps) - cfg.curb_height_m) < 0.05
    else:  # rural roads have no curbs
        assert abs(np.median(steps)) < 0.05


def test_rural_ground_has_a_small_scale_relief_off_the_road(towns: dict[str, Town]) -> None:
    """Meadows and verges are not a plane (a LiDAR's ground rings would repeat and pull
    KISS-ICP to rest): rural ground off the road has a ~1 m-scale relief of about
    ROUGHNESS_M, the road none; it comes from its own random stream, so a flat-ground town of
    the same seed (terrain_rough_m=0) has the same streets and buildings."""
    from dataclasses import replace

    from sibcl_fg.synth.terrain import ROUGHNESS_M

    rural = towns["rural"]
    flat = generate_town(replace(rural.config, terrain_rough_m=0.0))
    d = rural.terrain.heights_m - flat.terrain.heights_m
    road = np.isin(cv2.resize(rural.ground_class, d.shape[::-1],
                              interpolation=cv2.INTER_NEAREST), ROAD_IDS)  # fmt: skip
    far = cv2.erode((~road).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0  # >= 2 m off it
    inner = cv2.erode(road.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.all(d[inner] == 0.0)
    assert 0.7 * ROUGHNESS_M["rural"] < np.std(d[far]) < 1.3 * ROUGHNESS_M["rural"]
    # correlated over ~1 m, not per cell: neighbours (0.5 m) are alike
    pair = far[:, :-1] & far[:, 1:]
    assert np.corrcoef(d[:, :-1][pair], d[:, 1:][pair])[0, 1] > 0.5
    np.testing.assert_array_equal(rural.buildings.height_m, flat.buildings.height_m)
    for a, b in zip(rural.roads.polylines, flat.roads.polylines, strict=True):
        np.testing.assert_array_equal(a, b)
    assert ROUGHNESS_M["suburb"] == 0.0 and ROUGHNESS_M["downtown"] == 0.0


def test_summary_counts(towns: dict[str, Town]) -> None:
    s = town_summary(towns["downtown"])
    assert s["n_buildings"] == len(towns["downtown"].buildings.footprints)
    assert s["n_intersections"] >= 1 and s["road_length_m"] > 500
    assert abs(sum(s["class_fraction"].values()) - 1) < 1e-9
    with pytest.raises(ValueError):
        generate_town(TownConfig(style="city"))  # type: ignore[arg-type]

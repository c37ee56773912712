"""Procedural towns: `generate_town(TownConfig) -> Town`, deterministic from (style, seed).

Three styles share one pipeline:

1. **Streets** as dense polylines (style specific): `downtown` is a slightly rotated grid of
   60-110 m blocks with one or two curved avenues; `suburb` a perturbed grid with crescents
   (half-ellipse loops) and cul-de-sacs; `rural` a few long roads with filleted bends, one
   crossing and one or two connecting lanes (so that drives have loops).
2. **Planarisation**: street crossings become graph nodes (`RoadGraph`), streets are split
   into edges sampled every <= 1 m; short dead-end stubs are pruned.
3. **Placement** on a 0.5 m occupancy raster: parking lots, then buildings along the street
   frontages, then infill buildings (never on road, sidewalk or parking, never overlapping).
4. **Ground class raster** drawn with cv2 (land use, sidewalks, curbs, roads, markings,
   crosswalks, parking stalls) at `cfg.ground_res_m` over `Town.extent`, which is the core
   (`cfg.size_m` square centred on the origin) plus `cfg.margin_m` of fields on each side.
5. **Terrain** at `cfg.terrain_res_m`: large-scale slopes, 5-15 m bumps, road surfaces
   smoothed across their width with a slight crown, everything off the road raised by the
   curb height (styles with curbs), ground flattened under each building.
6. **Objects** checked against the rasters: trees (never on the road), poles and sign posts
   at the sidewalk edge, parked cars in the outer 2 m of streets with parking lanes and in
   parking lots, a different set of satellite cars, and moving traffic.

Street cross-section (streets with curbs): road | curb (0.3 m) | sidewalk | frontage.
Streets with parking lanes are >= 10.5 m wide, so that a vehicle driving 2 m right of the
centre line (half width 0.9 m) clears the parked cars (inner side 2 m from the road edge).
The per-edge cross-section is in `Town.extras` (`edge_sidewalk_m`, `edge_curb_m`,
`edge_parking`), with `core_half_m` (half side of the town core, m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sibcl_fg.synth.world import (
    CLASSES,
    TOWN_STYLES,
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

ROAD_CLASSES: tuple[str, ...] = ("road", "marking", "crosswalk")
"""Ground classes a vehicle may drive on."""
CURB_WIDTH_M = 0.3  # m, width of the curb ring between road and sidewalk
PARKING_LANE_M = 2.0  # m, parked cars stay within this distance of the road edge
LANE_OFFSET_M = 2.0  # m, lane centre right of the centre line (traffic and drives)
OCC_RES_M = 0.5  # m, resolution of the placement occupancy raster

_SHIFT = 3  # cv2 sub-pixel bits
_SCALE = 1 << _SHIFT
_C = CLASSES


# ============================================================================ style parameters
@dataclass(frozen=True)
class _Style:
    name: str
    curbs: bool  # streets have curbs and sidewalks; everything off the road is raised
    sidewalk_m: float
    street_w: float  # m, ordinary street width
    main_w: float  # m, through streets and avenues
    parking: bool  # ordinary streets have parking lanes
    park_occupancy: float  # chance that a kerb-side slot holds a car
    crosswalk_p: float  # chance that an intersection has crosswalks
    light_spacing_m: float  # street-light spacing along a street side (0: none)
    sign_p: float  # chance of a sign post on each approach of an intersection
    street_tree_p: float  # chance that a street has a row of street trees
    n_moving: tuple[int, int]


_STYLES: dict[str, _Style] = {
    "downtown": _Style(
        name="downtown", curbs=True, sidewalk_m=4.0, street_w=12.0, main_w=16.0, parking=True,
        park_occupancy=0.7, crosswalk_p=0.75, light_spacing_m=28.0, sign_p=0.75,
        street_tree_p=0.2, n_moving=(12, 20),
    ),
    "suburb": _Style(
        name="suburb", curbs=True, sidewalk_m=2.0, street_w=10.5, main_w=11.0, parking=True,
        park_occupancy=0.3, crosswalk_p=0.3, light_spacing_m=40.0, sign_p=0.4,
        street_tree_p=0.85, n_moving=(8, 14),
    ),
    "rural": _Style(
        name="rural", curbs=False, sidewalk_m=0.0, street_w=7.0, main_w=7.5, parking=False,
        park_occupancy=0.0, crosswalk_p=0.0, light_spacing_m=0.0, sign_p=0.5,
        street_tree_p=0.0, n_moving=(5, 8),
    ),
}  # fmt: skip


# ============================================================================ geometry helpers
def _rot2(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def _arc(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _resample(poly: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Uniform arc-length resampling with spacing <= step (end points kept)."""
    poly = np.asarray(poly, np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-9])
    poly = poly[keep]
    arc = _arc(poly)
    n = max(1, int(math.ceil(arc[-1] / step - 1e-9)))
    s = np.linspace(0.0, arc[-1], n + 1)
    return np.stack([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])], -1)


def _at(poly: np.ndarray, arc: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents at arc lengths s (clamped) along a polyline."""
    s = np.clip(np.asarray(s, np.float64), 0.0, arc[-1])
    i = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(poly) - 2)
    seg = poly[i + 1] - poly[i]
    ln = np.maximum(np.linalg.norm(seg, axis=-1), 1e-12)
    f = (s - arc[i]) / ln
    return poly[i] + f[..., None] * seg, seg / ln[..., None]


def _tangents(poly: np.ndarray) -> np.ndarray:
    t = np.gradient(poly, axis=0)
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


def _left(t: np.ndarray) -> np.ndarray:
    return np.stack([-t[..., 1], t[..., 0]], -1)


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _ccw(poly: np.ndarray) -> np.ndarray:
    return poly if _signed_area(poly) > 0 else poly[::-1].copy()


def _rect(c: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    """Counter-clockwise rectangle: `length` along heading `yaw`, `width` across."""
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [length / 2, width / 2]
    return local @ _rot2(yaw).T + c


def _footprint(
    rng: np.random.Generator, c: np.ndarray, length: float, depth: float, yaw: float, l_p: float
) -> np.ndarray:
    """A rectangle or (with probability l_p) an L-shape, counter-clockwise."""
    a, b = length / 2, depth / 2
    if rng.random() < l_p:
        ca = rng.uniform(0.35, 0.6) * length
        cb = rng.uniform(0.35, 0.6) * depth
        local = np.array(
            [[-a, -b], [a, -b], [a, b - cb], [a - ca, b - cb], [a - ca, b], [-a, b]], np.float64
        )
        local = local * rng.choice([-1.0, 1.0], size=2)
    else:
        local = np.array([[-a, -b], [a, -b], [a, b], [-a, b]], np.float64)
    return _ccw(local @ _rot2(yaw).T + c)


def _fillet(way: np.ndarray, radius: float, step: float = 0.5) -> np.ndarray:
    """Polyline through waypoints with circular arcs of `radius` at the interior corners."""
    way = np.asarray(way, np.float64)
    out = [way[0]]
    for k in range(1, len(way) - 1):
        d1 = way[k] - way[k - 1]
        d2 = way[k + 1] - way[k]
        l1, l2 = np.linalg.norm(d1), np.linalg.norm(d2)
        d1, d2 = d1 / l1, d2 / l2
        cross = d1[0] * d2[1] - d1[1] * d2[0]
        theta = math.atan2(cross, float(d1 @ d2))
        if abs(theta) < 1e-3:
            out.append(way[k])
            continue
        t = min(radius * math.tan(abs(theta) / 2), 0.45 * l1, 0.45 * l2)
        r = t / math.tan(abs(theta) / 2)
        p1 = way[k] - d1 * t
        n1 = _left(d1) * math.copysign(1.0, theta)
        centre = p1 + n1 * r
        a0 = math.atan2(p1[1] - centre[1], p1[0] - centre[0])
        n = max(2, int(math.ceil(r * abs(theta) / step)) + 1)
        ang = a0 + np.linspace(0.0, theta, n)
        out.extend(centre + r * np.stack([np.cos(ang), np.sin(ang)], -1))
    out.append(way[-1])
    return _resample(np.asarray(out), 1.0)


def _bezier2(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, n: int = 400) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def _clip_run(poly: np.ndarray, half: float) -> np.ndarray | None:
    """The longest run of consecutive points inside the square |x|, |y| <= half."""
    inside = np.all(np.abs(poly) <= half, axis=1)
    if not inside.any():
        return None
    d = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = int(np.argmax(ends - starts))
    run = poly[starts[k] : ends[k]]
    return run if len(run) >= 2 else None


# ============================================================================ raster helper
class _Grid:
    """A north-up raster over a square extent: cell (r, c) centre at (xmin + (c + .5) res, ...)."""

    def __init__(self, xmin: float, ymax: float, res: float, n: int):
        self.xmin, self.ymax, self.res, self.n = xmin, ymax, res, n

    def px(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64)
        return np.stack(
            [(xy[..., 0] - self.xmin) / self.res - 0.5, (self.ymax - xy[..., 1]) / self.res - 0.5],
            -1,
        )

    def ipts(self, xy: np.ndarray) -> np.ndarray:
        p = np.clip(self.px(xy) * _SCALE, -(2**28), 2**28)
        return np.round(p).astype(np.int32).reshape(-1, 1, 2)

    def fill(self, img: np.ndarray, polys: list[np.ndarray], val: int | float) -> None:
        if polys:
            cv2.fillPoly(img, [self.ipts(p) for p in polys], val, cv2.LINE_8, _SHIFT)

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
            pts.append(np.round(q.astype(np.float64) * _SCALE).astype(np.int32))
        cv2.polylines(img, pts, closed, val, th, cv2.LINE_8, _SHIFT)

    def disc(self, img: np.ndarray, c: np.ndarray, radius_m: float, val: int | float) -> None:
        p = self.ipts(c).reshape(2)
        cv2.circle(
            img,
            (int(p[0]), int(p[1])),
            int(round(radius_m / self.res * _SCALE)),
            val,
            -1,
            cv2.LINE_8,
            _SHIFT,
        )

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = np.asarray(xy, np.float64)
        c = np.clip(np.floor((xy[..., 0] - self.xmin) / self.res), 0, self.n - 1).astype(np.int64)
        r = np.clip(np.floor((self.ymax - xy[..., 1]) / self.res), 0, self.n - 1).astype(np.int64)
        return r, c

    def lookup(self, img: np.ndarray, xy: np.ndarray) -> np.ndarray:
        r, c = self.cells(xy)
        return img[r, c]


class _Occupancy:
    """Coarse raster of taken ground (roads, sidewalks, lots, buildings) for placement."""

    def __init__(self, half: float, res: float = OCC_RES_M):
        n = int(math.ceil(2 * half / res))
        self.g = _Grid(-half, half, res, n)
        self.img = np.zeros((n, n), np.uint8)

    def free(self, poly: np.ndarray) -> bool:
        p = self.g.px(poly)
        c0, r0 = np.floor(p.min(0)).astype(int) - 1
        c1, r1 = np.ceil(p.max(0)).astype(int) + 2
        if c0 < 0 or r0 < 0 or c1 > self.g.n or r1 > self.g.n:
            return False
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        q = np.round((p - [c0, r0]) * _SCALE).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [q], 1, cv2.LINE_8, _SHIFT)
        return not np.any(self.img[r0:r1, c0:c1] & mask)

    def add(self, poly: np.ndarray, margin_m: float = 0.0) -> None:
        self.g.fill(self.img, [poly], 1)
        if margin_m > 0:
            self.g.stroke(self.img, [poly], 1, 2 * margin_m, closed=True, simplify=False)


# ============================================================================ streets
@dataclass
class _Street:
    poly: np.ndarray  # (M, 2) m, 1 m sampling
    width: float  # m
    main: bool = False  # through street / avenue
    bulb: bool = False  # cul-de-sac: turning circle at the end


def _positions(rng: np.random.Generator, cover: float, gap: tuple[float, float], w: float):
    p = -cover + rng.uniform(10.0, 35.0)
    out = []
    while p <= cover - 10.0:
        out.append(p)
        p += rng.uniform(*gap) + w
    return np.asarray(out)


def _bump(line_t: np.ndarray, t0: float, length: float, amp: float) -> np.ndarray:
    """Lateral offset of a curved avenue: one smooth bulge (zero slope at both ends)."""
    u = np.clip((line_t - t0) / length, 0.0, 1.0)
    return amp * 0.5 * (1.0 - np.cos(2 * np.pi * u))


def _downtown_streets(rng: np.random.Generator, half: float, ext: float, st: _Style):
    alpha = math.radians(rng.uniform(5.0, 18.0)) * rng.choice([-1.0, 1.0])
    R = _rot2(alpha)
    cover = half * (abs(math.cos(alpha)) + abs(math.sin(alpha)))
    span = ext * 1.5
    t = np.arange(-span, span + 0.5, 1.0)
    streets: list[_Street] = []
    fam_pos = [_positions(rng, cover, (60.0, 110.0), st.street_w) for _ in range(2)]
    bumps: list[tuple[int, int, float, float, float]] = []  # family, line, t0, length, amp
    # the curved avenue: the column nearest the centre bulges into its wider neighbouring block
    for fam in (0, 1):
        pos = fam_pos[fam]
        if len(pos) == 0 or (fam == 1 and half < 190):
            continue
        k = int(np.argmin(np.abs(pos)))
        gaps = (
            pos[k] - pos[k - 1] if k > 0 else 200.0,
            pos[k + 1] - pos[k] if k + 1 < len(pos) else 200.0,
        )
        side = -1.0 if gaps[0] > gaps[1] else 1.0
        amp = float(np.clip(max(gaps) - 45.0, 25.0, 40.0))
        length = min(170.0, 1.3 * half)
        if fam == 0:
            tc = rng.uniform(-0.2, 0.2) * half
        else:  # keep the second bulge away from the first avenue
            k0, a0 = (bumps[0][1], abs(bumps[0][4])) if bumps else (0, 0.0)
            u0 = fam_pos[0][k0] if bumps else 0.0
            sgn = rng.choice([-1.0, 1.0])
            tc = u0 + sgn * (length / 2 + a0 + 30.0)
            if abs(tc) + length / 2 > 0.8 * half:
                tc = u0 - sgn * (length / 2 + a0 + 30.0)
            if abs(tc) + length / 2 > 0.8 * half:
                continue
        bumps.append((fam, k, tc - length / 2, length, side * amp))
    for fam in (0, 1):
        pos = fam_pos[fam]
        through = set(np.argsort(np.abs(pos))[:2].tolist()) if len(pos) > 2 else set()
        for k, p in enumerate(pos):
            d = np.zeros_like(t)
            main = k in through
            for bf, bk, t0, ln, amp in bumps:
                if bf == fam and bk == k:
                    d = _bump(t, t0, ln, amp)
                    main = True
            uv = np.stack([p + d, t], -1) if fam == 0 else np.stack([t, p + d], -1)
            poly = _clip_run(uv @ R.T, ext if main else half + 20.0)
            if poly is not None and len(poly) > 20:
                streets.append(_Street(_resample(poly), st.main_w if main else st.street_w, main))
    return streets, alpha


def _suburb_streets(rng: np.random.Generator, half: float, ext: float, st: _Style):
    alpha = math.radians(rng.uniform(-8.0, 8.0))
    R = _rot2(alpha)
    cover = half * (abs(math.cos(alpha)) + abs(math.sin(alpha)))
    span = ext * 1.5
    t = np.arange(-span, span + 0.5, 1.0)
    perturb = 7.0
    streets: list[_Street] = []
    fam_pos = [_positions(rng, cover, (95.0, 135.0), st.street_w) for _ in range(2)]
    fam_d: list[list[np.ndarray]] = [[], []]
    for fam in (0, 1):
        pos = fam_pos[fam]
        through = set(np.argsort(np.abs(pos))[:1].tolist())
        for k, p in enumerate(pos):
            d = np.zeros_like(t)
            for _ in range(2):
                lam = rng.uniform(120.0, 300.0)
                d += (
                    rng.uniform(0.4, 1.0)
                    * perturb
                    * np.sin(2 * np.pi * t / lam + rng.uniform(0, 6.3))
                )
            fam_d[fam].append(d)
            main = k in through
            uv = np.stack([p + d, t], -1) if fam == 0 else np.stack([t, p + d], -1)
            poly = _clip_run(uv @ R.T, ext if main else half + 20.0)
            if poly is not None and len(poly) > 20:
                streets.append(_Street(_resample(poly), st.main_w if main else st.street_w, main))
    # crescents and cul-de-sacs inside the blocks between rows k, k+1 and columns c, c+1
    cols, rows = fam_pos
    w = st.street_w
    blocks = []
    for k in range(len(rows) - 1):
        for c in range(len(cols) - 1):
            u_lo, u_hi = cols[c] + 2 * perturb + 18.0, cols[c + 1] - 2 * perturb - 18.0
            depth_max = rows[k + 1] - rows[k] - 2 * perturb - w - 30.0
            centre = R @ np.array([(cols[c] + cols[c + 1]) / 2, (rows[k] + rows[k + 1]) / 2])
            if u_hi - u_lo < 35.0 or depth_max < 28.0:
                continue
            blocks.append((float(np.abs(centre).max()), k, u_lo, u_hi, depth_max))
    inner = [b for b in blocks if b[0] <= half - 25.0]
    if not inner and blocks:  # tiny towns: at least the most central block gets a crescent
        inner = [min(blocks)]
    for i, (_, k, u_lo, u_hi, depth_max) in enumerate(inner):
        roll = rng.random()
        if i == 0 or roll < 0.4:  # crescent: a half ellipse from row k into the block and back
            chord = min(u_hi - u_lo, rng.uniform(45.0, 70.0))
            uc = rng.uniform(u_lo + chord / 2, max(u_lo + chord / 2, u_hi - chord / 2))
            depth = min(depth_max, rng.uniform(28.0, 45.0))
            dlt = math.asin(min(0.9, 4.0 / depth))
            phi = np.linspace(-dlt, np.pi + dlt, 600)
            u = uc + chord / 2 * np.cos(phi)
            v = rows[k] + np.interp(u, t, fam_d[1][k]) + depth * np.sin(phi)
            poly = np.stack([u, v], -1) @ R.T
            streets.append(_Street(_resample(poly), w - 0.5))
        elif i == 1 or roll < 0.7:  # cul-de-sac from row k+1 (going down into the block)
            uc = rng.uniform(u_lo + 10.0, u_hi - 10.0)
            ln = min(depth_max - 5.0, rng.uniform(35.0, 55.0))
            v_top = rows[k + 1] + np.interp(uc, t, fam_d[1][k + 1]) + 4.0
            v = np.linspace(v_top, v_top - 4.0 - ln, 200)
            u = uc + 3.0 * np.sin(np.linspace(0, rng.uniform(1.0, 2.5), 200))
            poly = np.stack([u, v], -1) @ R.T
            streets.append(_Street(_resample(poly), w - 0.5, bulb=True))
    return streets, alpha


def _rural_streets(rng: np.random.Generator, half: float, ext: float, st: _Style):
    S = 2 * half
    beta = math.radians(rng.uniform(-15.0, 15.0))
    R = _rot2(beta)
    sig = rng.choice([-1.0, 1.0])
    # road A, west to east, with a dog-leg in the core
    y1 = rng.uniform(-0.08, 0.08) * S
    w1 = np.array([-0.25 * S, y1])
    h1 = sig * math.radians(rng.uniform(35.0, 50.0))
    w2 = w1 + rng.uniform(0.15, 0.22) * S * np.array([math.cos(h1), math.sin(h1)])
    wa = np.array(
        [
            [-ext * 1.3, y1 + rng.uniform(-0.05, 0.05) * S],
            [-0.45 * S, y1 + rng.uniform(-0.02, 0.02) * S],
            w1,
            w2,
            [w2[0] + 0.3 * S, w2[1] + rng.uniform(-0.03, 0.03) * S],
            [ext * 1.3, w2[1] + rng.uniform(-0.08, 0.08) * S],
        ]
    )
    road_a = _fillet(wa, rng.uniform(40.0, 65.0))
    # road B, south to north, crossing A on its straight eastern part
    xb = w2[0] + rng.uniform(0.08, 0.16) * S
    wb = np.array(
        [
            [xb + rng.uniform(-0.06, 0.06) * S, -ext * 1.3],
            [xb + rng.uniform(-0.03, 0.03) * S, -0.3 * S],
            [xb, w2[1]],
            [xb + rng.uniform(-0.03, 0.03) * S, w2[1] + 0.3 * S],
            [xb + rng.uniform(-0.06, 0.06) * S, ext * 1.3],
        ]
    )
    road_b = _fillet(wb, rng.uniform(60.0, 120.0))

    def y_on(poly: np.ndarray, x: float) -> float:
        i = int(np.argmin(np.abs(poly[:, 0] - x)))
        return float(poly[i, 1])

    def x_on(poly: np.ndarray, y: float) -> float:
        i = int(np.argmin(np.abs(poly[:, 1] - y)))
        return float(poly[i, 0])

    def connector(xa: float, yb: float) -> np.ndarray:
        pa = np.array([xa, y_on(road_a, xa)])
        pb = np.array([x_on(road_b, yb), yb])
        ctrl = np.array([xa, yb])
        c = _bezier2(pa, ctrl, pb)
        t0 = (c[0] - c[1]) / np.linalg.norm(c[0] - c[1])
        t1 = (c[-1] - c[-2]) / np.linalg.norm(c[-1] - c[-2])
        return np.concatenate([[c[0] + 5.0 * t0], c, [c[-1] + 5.0 * t1]])

    streets = [
        _Street(_resample(_clip_run(road_a @ R.T, ext)), st.main_w, True),
        _Street(_resample(_clip_run(road_b @ R.T, ext)), st.street_w, True),
    ]
    lanes = [connector(-rng.uniform(0.28, 0.34) * S, -sig * rng.uniform(0.25, 0.32) * S)]
    if rng.random() < 1.0:  # a second loop on the other side of the crossing
        lanes.append(
            connector(rng.uniform(0.28, 0.34) * S, w2[1] + sig * rng.uniform(0.1, 0.15) * S)
        )
    for c in lanes:
        streets.append(_Street(_resample(c @ R.T), 6.5))
    return streets, beta


# ============================================================================ planarisation
def _seg_hits(a: np.ndarray, b: np.ndarray) -> list[tuple[float, float, np.ndarray]]:
    """Crossings of polylines a and b: (arc along a, arc along b, point)."""
    lo_b, hi_b = b.min(0) - 1.0, b.max(0) + 1.0
    lo_a, hi_a = a.min(0) - 1.0, a.max(0) + 1.0
    sa = np.flatnonzero(
        np.all((np.maximum(a[:-1], a[1:]) >= lo_b) & (np.minimum(a[:-1], a[1:]) <= hi_b), 1)
    )
    sb = np.flatnonzero(
        np.all((np.maximum(b[:-1], b[1:]) >= lo_a) & (np.minimum(b[:-1], b[1:]) <= hi_a), 1)
    )
    if len(sa) == 0 or len(sb) == 0:
        return []
    p, r = a[sa], a[sa + 1] - a[sa]
    q, s = b[sb], b[sb + 1] - b[sb]
    den = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]
    qp = q[None] - p[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (qp[..., 0] * s[None, :, 1] - qp[..., 1] * s[None, :, 0]) / den
        uu = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / den
    ok = (np.abs(den) > 1e-12) & (tt >= 0) & (tt < 1) & (uu >= 0) & (uu < 1)
    ia, ib = np.nonzero(ok)
    arc_a, arc_b = _arc(a), _arc(b)
    out = []
    for i, j in zip(ia, ib, strict=True):
        ta, ub = tt[i, j], uu[i, j]
        pt = p[i] + ta * r[i]
        la = arc_a[sa[i]] + ta * (arc_a[sa[i] + 1] - arc_a[sa[i]])
        lb = arc_b[sb[j]] + ub * (arc_b[sb[j] + 1] - arc_b[sb[j]])
        out.append((float(la), float(lb), pt))
    return out


def _planarise(streets: list[_Street], merge_m: float = 6.0, stub_m: float = 15.0):
    """Crossings -> nodes, streets split into edges; returns (nodes, edges, polys, street_of)."""
    polys = [s.poly for s in streets]
    n = len(polys)
    boxes = [(p.min(0), p.max(0)) for p in polys]
    hits: list[tuple[int, float, np.ndarray]] = []
    for i in range(n):
        for j in range(i + 1, n):
            if np.any(boxes[i][0] > boxes[j][1] + 1) or np.any(boxes[j][0] > boxes[i][1] + 1):
                continue
            for la, lb, pt in _seg_hits(polys[i], polys[j]):
                hits.append((i, la, pt))
                hits.append((j, lb, pt))
    # cluster crossing points into nodes
    centres: list[np.ndarray] = []
    members: list[list[np.ndarray]] = []
    hit_node = np.zeros(len(hits), np.int64)
    for h in range(0, len(hits), 2):
        pt = hits[h][2]
        k = -1
        for ci, c in enumerate(centres):
            if np.linalg.norm(c - pt) < merge_m:
                k = ci
                break
        if k < 0:
            centres.append(pt.copy())
            members.append([pt])
            k = len(centres) - 1
        else:
            members[k].append(pt)
            centres[k] = np.mean(members[k], axis=0)
        hit_node[h] = hit_node[h + 1] = k
    nodes = list(centres)
    per_street: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for h, (si, la, _) in enumerate(hits):
        per_street[si].append((la, int(hit_node[h])))
    edges: list[tuple[int, int]] = []
    epolys: list[np.ndarray] = []
    street_of: list[int] = []
    for si, poly in enumerate(polys):
        arc = _arc(poly)
        lst = sorted(per_street[si])
        ends = []
        for end_s, end_p in ((0.0, poly[0]), (arc[-1], poly[-1])):
            k = -1
            for ci, c in enumerate(nodes):
                if np.linalg.norm(c - end_p) < 1.0:
                    k = ci
                    break
            if k < 0:
                nodes.append(end_p.copy())
                k = len(nodes) - 1
            ends.append((end_s, k))
        lst = [ends[0], *lst, ends[1]]
        dedup = [lst[0]]
        for s_, k in lst[1:]:
            if k == dedup[-1][1]:
                continue
            dedup.append((s_, k))
        for (s0, k0), (s1, k1) in zip(dedup[:-1], dedup[1:], strict=True):
            if s1 - s0 < 1.0 or k0 == k1:
                continue
            inner = (arc > s0 + 0.5) & (arc < s1 - 0.5)
            p0, _ = _at(poly, arc, np.array([s0]))
            p1, _ = _at(poly, arc, np.array([s1]))
            sub = np.concatenate([p0, poly[inner], p1])
            sub = _resample(sub, 1.0)
            # snap the ends onto the node centres, blending over 10 m (no kinks)
            sa = _arc(sub)
            ln = sa[-1]
            blend = min(10.0, ln / 3)
            w0 = np.clip(1 - sa / blend, 0, 1)[:, None]
            w1 = np.clip(1 - (ln - sa) / blend, 0, 1)[:, None]
            sub = sub + w0 * (nodes[k0] - sub[0]) + w1 * (nodes[k1] - sub[-1])
            edges.append((k0, k1))
            epolys.append(_resample(sub, 1.0))
            street_of.append(si)
    # prune short dead-end stubs (overshoots of T-junctions), repeatedly
    alive = np.ones(len(edges), bool)
    while True:
        deg = np.zeros(len(nodes), np.int64)
        for e, (a, b) in enumerate(edges):
            if alive[e]:
                deg[a] += 1
                deg[b] += 1
        kill = [
            e
            for e, (a, b) in enumerate(edges)
            if alive[e]
            and (deg[a] == 1 or deg[b] == 1)
            and _arc(epolys[e])[-1] < stub_m
            and not (deg[a] == 1 and deg[b] == 1)
        ]
        if not kill:
            break
        alive[kill] = False
    used = sorted({k for e, ab in enumerate(edges) if alive[e] for k in ab})
    remap = {k: i for i, k in enumerate(used)}
    out_nodes = np.array([nodes[k] for k in used], np.float64).reshape(-1, 2)
    out_edges = [(remap[a], remap[b]) for e, (a, b) in enumerate(edges) if alive[e]]
    out_polys = [p for e, p in enumerate(epolys) if alive[e]]
    out_street = [s for e, s in enumerate(street_of) if alive[e]]
    # polylines must start/end exactly at their nodes
    for e, (a, b) in enumerate(out_edges):
        out_polys[e][0] = out_nodes[a]
        out_polys[e][-1] = out_nodes[b]
    return out_nodes, out_edges, out_polys, out_street


# ============================================================================ graph helpers
def node_degrees(roads: RoadGraph) -> np.ndarray:
    """Number of edge ends at each node."""
    deg = np.zeros(len(roads.nodes_xy), np.int64)
    for a, b in roads.edges:
        deg[a] += 1
        deg[b] += 1
    return deg


def edge_clearances_m(roads: RoadGraph) -> np.ndarray:
    """(E, 2) m: distance along each edge from its start / end node to where crossing roads end.

    Half the widest other road at the node + 1.5 m at intersections (degree >= 3), 0 at ends
    and joints. Markings stop there, crosswalks span the next 3 m, drives start turning there,
    and parked cars keep 10 m further away.
    """
    inc: list[list[int]] = [[] for _ in range(len(roads.nodes_xy))]
    for e, (a, b) in enumerate(roads.edges):
        inc[a].append(e)
        if b != a:
            inc[b].append(e)
    out = np.zeros((len(roads.edges), 2))
    for e, ab in enumerate(roads.edges):
        for j, nd in enumerate(ab):
            others = [roads.widths_m[o] for o in inc[nd] if o != e]
            out[e, j] = float(max(others)) / 2 + 1.5 if len(others) >= 2 else 0.0
    return out


# ============================================================================ generator
def _land_use(
    rng: np.random.Generator,
    g: _Grid,
    img: np.ndarray,
    ext: float,
    half: float,
    angle: float,
    style: str,
) -> list[np.ndarray]:
    """Field parcels over the extent and the core's background; returns the parcel polygons."""
    R = _rot2(angle)
    parcels = []
    span = ext * 1.5
    u = -span
    classes = np.array([_C["field"], _C["grass"], _C["dirt"], _C["field"]], np.uint8)
    probs = [0.45, 0.3, 0.1, 0.15]
    while u < span:
        du = rng.uniform(60.0, 160.0)
        v = -span
        while v < span:
            dv = rng.uniform(40.0, 130.0)
            poly = np.array([[u, v], [u + du, v], [u + du, v + dv], [u, v + dv]]) @ R.T
            cls = int(classes[rng.choice(4, p=probs)])
            g.fill(img, [poly], cls)
            parcels.append(poly)
            v += dv
        u += du
    core = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    if style == "suburb":
        g.fill(img, [core], _C["grass"])
    elif style == "downtown":
        g.fill(img, [core], _C["sidewalk"])
        # courtyards, small parks and waste ground between the buildings
        u = -half * 1.5
        while u < half * 1.5:
            du = rng.uniform(15.0, 40.0)
            v = -half * 1.5
            while v < half * 1.5:
                dv = rng.uniform(15.0, 40.0)
                roll = rng.random()
                if roll < 0.35:
                    poly = np.array([[u, v], [u + du, v], [u + du, v + dv], [u, v + dv]]) @ R.T
                    poly = np.clip(poly, -half, half)
                    g.fill(img, [poly], _C["grass"] if roll < 0.28 else _C["dirt"])
                v += dv
            u += du
    return parcels


def generate_town(cfg: TownConfig) -> Town:
    """A procedural town of `cfg.style`, deterministic from (style, seed)."""
    if cfg.style not in _STYLES:
        raise ValueError(f"unknown town style {cfg.style!r}; choose one of {TOWN_STYLES}")
    st = _STYLES[cfg.style]
    style_id = TOWN_STYLES.index(cfg.style)
    rng = np.random.default_rng([int(cfg.seed), style_id, 20230529])
    half = cfg.size_m / 2
    ext = half + max(0.0, float(cfg.margin_m))
    extent = (-ext, -ext, ext, ext)

    # ---------------------------------------------------------------- streets and graph
    if cfg.style == "downtown":
        streets, angle = _downtown_streets(rng, half, ext, st)
    elif cfg.style == "suburb":
        streets, angle = _suburb_streets(rng, half, ext, st)
    else:
        streets, angle = _rural_streets(rng, half, ext, st)
    nodes, edges, polys, street_of = _planarise(streets)
    widths = np.array([streets[s].width for s in street_of], np.float64)
    roads = RoadGraph(nodes_xy=nodes, edges=edges, polylines=polys, widths_m=widths)
    deg = node_degrees(roads)
    clear = edge_clearances_m(roads)
    arcs = [_arc(p) for p in polys]
    in_core = np.array(
        [np.mean(np.all(np.abs(p) <= half + 5.0, axis=1)) > 0.5 for p in polys], bool
    )
    sidewalk = np.where(in_core & st.curbs, st.sidewalk_m, 0.0)
    curb = np.where(in_core & st.curbs, CURB_WIDTH_M, 0.0)
    parking = in_core & st.parking & (widths >= 10.5)
    bulbs = []  # (centre, radius) turning circles at cul-de-sac ends
    for e, (a, b) in enumerate(edges):
        if streets[street_of[e]].bulb:
            for nd in (a, b):
                if deg[nd] == 1:
                    bulbs.append((nodes[nd], 9.0, e))
    E = len(edges)

    # ---------------------------------------------------------------- occupancy (placement)
    occ = _Occupancy(ext)
    for e in range(E):
        occ.g.stroke(occ.img, [polys[e]], 1, widths[e] + 2 * (curb[e] + sidewalk[e]) + 0.4)
    for c, r, e in bulbs:
        occ.g.disc(occ.img, c, r + curb[e] + sidewalk[e] + 0.2, 1)

    def frontage(e: int, side: float, s: float):
        p, t = _at(polys[e], arcs[e], np.array([s]))
        return p[0], t[0], _left(t[0]) * side, math.atan2(t[0, 1], t[0, 0])

    # ---------------------------------------------------------------- parking lots
    lots: list[tuple[np.ndarray, np.ndarray, float, float, float]] = []  # poly, origin, yaw, L, D
    area = (cfg.size_m / 500) ** 2
    n_lots = {"downtown": round(5 * area) + 1, "suburb": round(2 * area) + 1}.get(cfg.style, 0)
    core_edges = [e for e in range(E) if in_core[e] and arcs[e][-1] > 60.0]
    tries = 0
    while len(lots) < n_lots and core_edges and tries < 60:
        tries += 1
        e = core_edges[int(rng.integers(len(core_edges)))]
        side = rng.choice([-1.0, 1.0])
        ln, dp = rng.uniform(30.0, 50.0), rng.choice([17.0, 34.0])
        s_lo = clear[e, 0] + 5 + ln / 2
        s = rng.uniform(s_lo, max(s_lo + 1, arcs[e][-1] - clear[e, 1] - 5 - ln / 2))
        p, t, n, yaw = frontage(e, side, s)
        setback = widths[e] / 2 + curb[e] + sidewalk[e] + 0.6
        c = p + n * (setback + dp / 2)
        poly = _rect(c, ln, dp, yaw)
        if np.any(np.abs(poly) > half - 2) or not occ.free(poly):
            continue
        occ.add(poly, 1.0)
        # stalls are laid out from the street-side edge of the lot (origin), depth along n
        origin = p + n * setback - t * ln / 2
        lots.append((poly, origin, yaw, ln, dp if side > 0 else -dp))

    # ---------------------------------------------------------------- buildings
    fps: list[np.ndarray] = []
    heights: list[float] = []

    def try_building(poly: np.ndarray, h: float, gap: float, in_core_only: bool = True) -> bool:
        if in_core_only and np.any(np.abs(poly) > half):
            return False
        if np.any(np.abs(poly) > ext - 2) or not occ.free(poly):
            return False
        occ.add(poly, gap)
        fps.append(poly)
        heights.append(h)
        return True

    if cfg.style in ("downtown", "suburb"):
        dt = cfg.style == "downtown"
        for e in range(E):
            if not in_core[e]:
                continue
            for side in (-1.0, 1.0):
                s = clear[e, 0] + rng.uniform(0.0, 4.0)
                while s < arcs[e][-1] - clear[e, 1]:
                    if dt:
                        fw, dp, gap = (
                            rng.uniform(14, 34),
                            rng.uniform(16, 34),
                            rng.uniform(1.0, 2.0),
                        )
                        front = rng.uniform(0.6, 1.5)
                    else:
                        fw, dp, gap = rng.uniform(9, 14), rng.uniform(8, 12), rng.uniform(7, 12)
                        front = rng.uniform(4.0, 8.0)
                    p, t, n, yaw = frontage(e, side, s + fw / 2)
                    setback = widths[e] / 2 + curb[e] + sidewalk[e] + front
                    h = (10.0 + 20.0 * rng.beta(1.6, 2.6)) if dt else rng.uniform(4.5, 9.0)
                    lp = 0.2 if dt else 0.4
                    ok = False
                    for shrink in (1.0, 0.65):
                        c = p + n * (setback + dp * shrink / 2)
                        poly = _footprint(rng, c, fw, dp * shrink, yaw, lp)
                        if try_building(poly, h, 1.0 if dt else 2.5):
                            ok = True
                            break
                    s += (fw + gap) if ok else 3.0
        # infill of block interiors
        n_try = int(cfg.size_m**2 / (50.0 if dt else 400.0))
        for _ in range(n_try):
            c = rng.uniform(-half, half, 2)
            if dt:
                fw, dp = rng.uniform(10, 30), rng.uniform(10, 30)
                h = 10.0 + 20.0 * rng.beta(1.6, 2.6)
            else:
                fw, dp = rng.uniform(8, 13), rng.uniform(8, 12)
                h = rng.uniform(4.5, 9.0)
            yaw = angle + rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.03)
            try_building(_footprint(rng, c, fw, dp, yaw, 0.25), h, 1.0 if dt else 3.0)
    farms: list[np.ndarray] = []  # farm yards (dirt)
    if cfg.style == "rural":
        n_farms = int(rng.integers(2, 5))
        cand = [e for e in range(E) if arcs[e][-1] > 80.0]
        tries = 0
        while len(farms) < n_farms and cand and tries < 60:
            tries += 1
            e = cand[int(rng.integers(len(cand)))]
            side = rng.choice([-1.0, 1.0])
            s = rng.uniform(30.0, arcs[e][-1] - 30.0)
            p, t, n, yaw = frontage(e, side, s)
            ly, dy = rng.uniform(35, 60), rng.uniform(30, 50)
            c = p + n * (widths[e] / 2 + 12.0 + dy / 2)
            yard = _rect(c, ly, dy, yaw)
            if np.any(np.abs(yard) > ext - 10) or not occ.free(yard):
                continue
            if np.all(np.abs(c) > half) and rng.random() < 0.7:
                continue  # farms mostly in the core
            farms.append(yard)
            nb = int(rng.integers(1, 4))
            for k in range(nb):
                for _ in range(8):
                    off = rng.uniform(-0.3, 0.3, 2) * [ly, dy]
                    bl, bd = (
                        (rng.uniform(9, 14), rng.uniform(8, 11))
                        if k == 0
                        else (rng.uniform(14, 28), rng.uniform(9, 16))
                    )
                    poly = _footprint(rng, c + _rot2(yaw) @ off, bl, bd, yaw, 0.3 if k == 0 else 0)
                    if np.all(np.abs(poly) < ext - 5) and occ.free(poly):
                        occ.add(poly, 3.0)
                        fps.append(poly)
                        heights.append(rng.uniform(4.0, 6.5) if k == 0 else rng.uniform(3.5, 6.5))
                        break
            occ.add(yard, 0.0)

    # ---------------------------------------------------------------- ground class raster
    res = cfg.ground_res_m
    n_px = int(round(2 * ext / res))
    g = _Grid(-ext, ext, res, n_px)
    ground = np.empty((n_px, n_px), np.uint8)
    ground[:] = _C["grass"]
    parcels = _land_use(rng, g, ground, ext, half, angle, cfg.style)
    g.fill(ground, farms, _C["dirt"])
    g.fill(ground, [lot[0] for lot in lots], _C["parking"])
    g.fill(ground, fps, _C["sidewalk"])  # paved ground under the buildings (3D prisms)
    # cross-section bands: sidewalk, curb ring, asphalt (ring widths >= 1 px each side)
    groups: dict[tuple[float, float, float], list[int]] = {}
    for e in range(E):
        groups.setdefault((float(widths[e]), float(curb[e]), float(sidewalk[e])), []).append(e)

    def px(m: float) -> int:  # round half up (0.3 m at 0.2 m is 2 px, not 1)
        return max(1, int(math.floor(m / res + 0.5 + 1e-6)))

    bands = sorted(groups.items())
    for (w, cb, sw), es in bands:
        if sw > 0:
            th = px(w) + 2 * px(cb) + 2 * px(sw)
            g.stroke(ground, [polys[e] for e in es], _C["sidewalk"], 0, th_px=th)
    for c, r, e in bulbs:
        if sidewalk[e] > 0:
            g.disc(ground, c, r + curb[e] + sidewalk[e], _C["sidewalk"])
    if not st.curbs:  # dirt shoulders along country roads
        for (w, _, _), es in bands:
            g.stroke(ground, [polys[e] for e in es], _C["dirt"], 0, th_px=px(w) + 2 * px(0.8))
    for (w, cb, _), es in bands:
        if cb > 0:
            g.stroke(ground, [polys[e] for e in es], _C["curb"], 0, th_px=px(w) + 2 * px(cb))
    for c, r, e in bulbs:
        if curb[e] > 0:
            g.disc(ground, c, r + max(CURB_WIDTH_M, res), _C["curb"])
    # asphalt (margin edges of curb styles have no curb)
    for (w, _, _), es in bands:
        g.stroke(ground, [polys[e] for e in es], _C["road"], 0, th_px=px(w))
    for c, r, _ in bulbs:
        g.disc(ground, c, r, _C["road"])
    # markings: dashed centre line and edge lines (or parking-lane lines), crosswalks
    line_w = max(0.15, res)
    dashes: list[np.ndarray] = []
    edge_lines: list[np.ndarray] = []
    cross_polys: list[np.ndarray] = []
    cw_node = rng.random(len(nodes)) < st.crosswalk_p
    dash_len, period = (3.0, 9.0) if st.curbs else (4.5, 12.0)
    for e, (a, b) in enumerate(edges):
        ln = arcs[e][-1]
        s0, s1 = (
            clear[e, 0] + (4.0 if clear[e, 0] > 0 else 0.0),
            ln - clear[e, 1] - (4.0 if clear[e, 1] > 0 else 0.0),
        )
        if bulbs and any(be == e for _, _, be in bulbs):
            if deg[b] == 1:
                s1 -= 9.0
            if deg[a] == 1:
                s0 += 9.0
        if s1 - s0 < 3.0:
            continue
        starts = np.arange(s0 + rng.uniform(0, period - dash_len), s1 - dash_len, period)
        for d0 in starts:
            pts, _ = _at(polys[e], arcs[e], np.linspace(d0, d0 + dash_len, 4))
            dashes.append(pts)
        ss = np.arange(s0, s1, 1.0)
        ss = np.append(ss, s1)
        pts, tg = _at(polys[e], arcs[e], ss)
        off = widths[e] / 2 - (PARKING_LANE_M + 0.1 if parking[e] else 0.3)
        for side in (-1.0, 1.0):
            edge_lines.append(pts + _left(tg) * side * off)
        for j, nd in enumerate((a, b)):
            if not cw_node[nd] or deg[nd] < 3 or ln < 2 * (clear[e].max() + 8):
                continue
            sc = clear[e, j] + 1.5 if j == 0 else ln - clear[e, j] - 1.5
            p, t = _at(polys[e], arcs[e], np.array([sc]))
            yaw = math.atan2(t[0, 1], t[0, 0])
            for lat in np.arange(-widths[e] / 2 + 0.75, widths[e] / 2 - 0.5, 1.0):
                cross_polys.append(_rect(p[0] + _left(t[0]) * lat, 3.0, 0.5, yaw))
    g.stroke(ground, dashes, _C["marking"], line_w, simplify=False)
    g.stroke(ground, edge_lines, _C["marking"], line_w)
    g.fill(ground, cross_polys, _C["crosswalk"])
    # parking stall lines
    stall_lines = []
    for _, origin, yaw, ln, dp in lots:
        t = np.array([math.cos(yaw), math.sin(yaw)])
        n = _left(t) * math.copysign(1.0, dp)
        depth = abs(dp)
        rows = [(0.0, 5.0), (depth - 5.0, depth)] if depth >= 17 else [(0.0, 5.0)]
        if depth >= 34:
            rows = [(0.0, 5.0), (11.0, 16.0), (18.0, 23.0), (29.0, 34.0)]
        for d0, d1 in rows:
            for u in np.arange(1.0, ln - 0.9, 2.5):
                stall_lines.append(np.array([origin + t * u + n * d0, origin + t * u + n * d1]))
    g.stroke(ground, stall_lines, _C["marking"], line_w, simplify=False)

    # ---------------------------------------------------------------- terrain
    terrain = _terrain(cfg, rng, ext, ground, g, st.curbs)
    tg = _Grid(terrain.xmin, terrain.ymax, terrain.res_m, terrain.heights_m.shape[0])
    # flatten the ground under each footprint, then base = lowest terrain under it
    masks = []
    for fp in fps:
        p = tg.px(fp)
        c0, r0 = np.maximum(np.floor(p.min(0)).astype(int) - 2, 0)
        c1, r1 = np.minimum(np.ceil(p.max(0)).astype(int) + 3, tg.n)
        win = terrain.heights_m[r0:r1, c0:c1]
        mask = np.zeros(win.shape, np.uint8)
        q = np.round((p - [c0, r0]) * _SCALE).astype(np.int32).reshape(-1, 1, 2)
        cv2.fillPoly(mask, [q], 1, cv2.LINE_8, _SHIFT)
        if mask.any():
            win[mask > 0] = win[mask > 0].min()
        masks.append((r0, c0, mask))
    base = np.zeros(len(fps))
    for i, (fp, (r0, c0, mask)) in enumerate(zip(fps, masks, strict=True)):
        ring = _resample(np.concatenate([fp, fp[:1]]), 0.25)
        z = terrain.height(ring[:, 0], ring[:, 1])
        zmin = float(z.min())
        if mask.any():
            win = terrain.heights_m[r0 : r0 + mask.shape[0], c0 : c0 + mask.shape[1]]
            zmin = min(zmin, float(win[mask > 0].min()))
        base[i] = zmin

    # ---------------------------------------------------------------- trees, poles, cars
    road_ids = np.array([_C[c] for c in ROAD_CLASSES], np.uint8)
    bld_mask = np.zeros_like(occ.img)
    occ.g.fill(bld_mask, fps, 1)
    bld_dist = cv2.distanceTransform((1 - bld_mask).astype(np.uint8), cv2.DIST_L2, 5) * OCC_RES_M

    def clear_of_road(xy: np.ndarray, radius: float) -> np.ndarray:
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
            cls = g.lookup(ground, xy + radius * np.array([dx, dy]))
            ok &= ~np.isin(cls, road_ids) & (cls != _C["curb"])
        return ok & np.all(np.abs(xy) < ext - 1, axis=1)

    trees = _make_trees(
        rng,
        cfg,
        st,
        roads,
        arcs,
        clear,
        sidewalk,
        curb,
        in_core,
        fps,
        parcels,
        farms,
        half,
        ext,
        clear_of_road,
        occ,
        bld_dist,
        ground,
        g,
    )
    poles = _make_poles(
        rng, st, roads, arcs, clear, sidewalk, curb, deg, clear_of_road, occ, bld_dist
    )
    parked, spare = _make_parked(rng, st, roads, arcs, clear, parking, lots, farms, ground, g)
    sat = _satellite_cars(rng, parked, spare)
    moving = _make_moving(rng, st, roads, arcs, ext)
    nb = len(fps)
    buildings = Buildings(
        footprints=fps,
        base_z_m=base,
        height_m=np.asarray(heights, np.float64).reshape(nb),
        roof_style=rng.integers(0, 4, nb),
        facade_style=rng.integers(0, 4, nb),
    )
    extras = {
        "core_half_m": half,
        "grid_angle_rad": float(angle),
        "edge_sidewalk_m": sidewalk,
        "edge_curb_m": curb,
        "edge_parking": parking,
        "parking_lots": [lot[0] for lot in lots],
    }
    return Town(
        config=cfg,
        extent=extent,
        ground_class=ground,
        terrain=terrain,
        roads=roads,
        buildings=buildings,
        trees=trees,
        poles=poles,
        parked_cars=parked,
        satellite_cars=sat,
        moving_cars=moving,
        extras=extras,
    )


# ============================================================================ terrain
def _terrain(
    cfg: TownConfig,
    rng: np.random.Generator,
    ext: float,
    ground: np.ndarray,
    g: _Grid,
    curbs: bool,
) -> Terrain:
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
    road_fine = np.isin(ground, [_C[c] for c in ROAD_CLASSES]).astype(np.uint8) * 255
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
    heights = np.where(road > 0, sm + crown, (1 - w) * sm + w * h + raise_m)
    heights = heights.astype(np.float32)
    return Terrain(xmin=-ext, ymax=ext, res_m=res, heights_m=heights)


# ============================================================================ objects
def _tree_params(rng: np.random.Generator, n: int, scale: float = 1.0):
    canopy = rng.uniform(1.8, 4.5, n) * scale
    return (
        rng.uniform(0.12, 0.3, n) * np.sqrt(scale),
        rng.uniform(1.8, 3.5, n),
        canopy,
        canopy * rng.uniform(0.7, 1.1, n),
    )


def _thin(xy: np.ndarray, min_d: float, ok: np.ndarray | None = None) -> np.ndarray:
    """Greedy thinning: keep points (in order) no closer than min_d to an earlier kept one."""
    keep = np.zeros(len(xy), bool)
    cell: dict[tuple[int, int], list[int]] = {}
    for i in np.flatnonzero(ok) if ok is not None else range(len(xy)):
        kx, ky = int(xy[i, 0] // min_d), int(xy[i, 1] // min_d)
        near = False
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in cell.get((kx + dx, ky + dy), ()):
                    if (xy[j, 0] - xy[i, 0]) ** 2 + (xy[j, 1] - xy[i, 1]) ** 2 < min_d * min_d:
                        near = True
        if not near:
            cell.setdefault((kx, ky), []).append(i)
            keep[i] = True
    return keep


def _make_trees(
    rng,
    cfg,
    st,
    roads,
    arcs,
    clear,
    sidewalk,
    curb,
    in_core,
    fps,
    parcels,
    farms,
    half,
    ext,
    clear_of_road,
    occ,
    bld_dist,
    ground,
    g,
) -> Trees:
    pts: list[np.ndarray] = []
    style = cfg.style
    E = len(roads.edges)
    for e in range(E):
        w = roads.widths_m[e]
        if style == "rural":
            if rng.random() < 0.35 and arcs[e][-1] > 60:  # a tree row along part of the road
                s0 = rng.uniform(0, arcs[e][-1] * 0.5)
                ss = np.arange(s0, min(arcs[e][-1], s0 + rng.uniform(80, 250)), rng.uniform(7, 10))
                side = rng.choice([-1.0, 1.0])
                p, t = _at(roads.polylines[e], arcs[e], ss)
                pts.append(p + _left(t) * side * (w / 2 + rng.uniform(3.5, 5.0)))
            continue
        if not in_core[e] or rng.random() > st.street_tree_p:
            continue
        step = rng.uniform(9.0, 14.0) if style == "suburb" else rng.uniform(12.0, 18.0)
        ss = np.arange(clear[e, 0] + 5, arcs[e][-1] - clear[e, 1] - 5, step)
        if len(ss) == 0:
            continue
        p, t = _at(roads.polylines[e], arcs[e], ss)
        for side in (-1.0, 1.0):
            if style == "suburb":  # in the front gardens just behind the sidewalk
                off = w / 2 + curb[e] + sidewalk[e] + 1.5
            else:  # tree pits at the outer edge of the sidewalk
                off = w / 2 + curb[e] + sidewalk[e] - 1.0
            keep = rng.random(len(ss)) < 0.8
            pts.append((p + _left(t) * side * off + rng.normal(0, 0.2, p.shape))[keep])
    # gardens / courtyards / field edges
    if style == "suburb":
        for fp in fps:
            for _ in range(int(rng.integers(1, 5))):
                c = fp.mean(0) + rng.normal(0, 12.0, 2)
                pts.append(c[None])
    elif style == "downtown":
        n = int(cfg.size_m**2 / 8000)
        pts.append(rng.uniform(-half, half, (n, 2)))
    else:
        for poly in parcels:
            if rng.random() < 0.15:  # a hedgerow along one parcel edge
                k = int(rng.integers(4))
                a, b = poly[k], poly[(k + 1) % 4]
                ln = np.linalg.norm(b - a)
                ss = np.arange(3, ln - 3, rng.uniform(6, 9))
                pts.append(a + (b - a) * (ss / ln)[:, None] + rng.normal(0, 0.3, (len(ss), 2)))
        for yard in farms:
            c = yard.mean(0)
            pts.append(c + rng.normal(0, 20.0, (int(rng.integers(3, 9)), 2)))
    # a few scattered trees in the margin fields
    n_m = int((2 * ext) ** 2 / 20000)
    m = rng.uniform(-ext, ext, (n_m, 2))
    pts.append(m[np.any(np.abs(m) > half, axis=1)])
    xy = np.concatenate([p.reshape(-1, 2) for p in pts]) if pts else np.zeros((0, 2))
    n = len(xy)
    tr, th, cr, ch = _tree_params(rng, n)
    # never on road: trunk clear of road and curb classes; canopy clear of walls
    ok = clear_of_road(xy, 1.0) & (occ.g.lookup(bld_dist, xy) > 0.6 * cr + 0.5)
    cls = g.lookup(ground, xy)
    ok &= np.isin(cls, [_C["grass"], _C["sidewalk"], _C["field"], _C["dirt"]])
    keep = _thin(xy, 3.0, ok)  # no two trunks closer than 3 m
    return Trees(
        xy=xy[keep].copy(),
        trunk_radius_m=tr[keep],
        trunk_height_m=th[keep],
        canopy_radius_m=cr[keep],
        canopy_half_height_m=ch[keep],
    )


def _make_poles(
    rng, st, roads, arcs, clear, sidewalk, curb, deg, clear_of_road, occ, bld_dist
) -> Poles:
    xy, rad, hgt, sign, syaw = [], [], [], [], []

    def add(p: np.ndarray, r: np.ndarray, h: np.ndarray, s: bool, yaw: np.ndarray) -> None:
        xy.append(p.reshape(-1, 2))
        rad.append(np.broadcast_to(r, len(p)).astype(np.float64))
        hgt.append(np.broadcast_to(h, len(p)).astype(np.float64))
        sign.append(np.full(len(p), s))
        syaw.append(np.broadcast_to(yaw, len(p)).astype(np.float64))

    for e, (a, b) in enumerate(roads.edges):
        w = roads.widths_m[e]
        poly, ln = roads.polylines[e], arcs[e][-1]
        kerb = w / 2 + curb[e] + 0.7 if sidewalk[e] > 0 else w / 2 + 2.5
        if st.light_spacing_m > 0 and sidewalk[e] > 0:  # street lights, alternating sides
            ss = np.arange(clear[e, 0] + 3, ln - clear[e, 1] - 3, st.light_spacing_m / 2)
            if len(ss):
                p, t = _at(poly, arcs[e], ss)
                side = np.where(np.arange(len(ss)) % 2 == 0, 1.0, -1.0)[:, None]
                if st.name == "downtown":
                    side = np.concatenate([side, -side])
                    p, t = np.concatenate([p, p]), np.concatenate([t, t])
                add(
                    p + _left(t) * side * kerb,
                    rng.uniform(0.1, 0.15, len(p)),
                    rng.uniform(6.0, 9.0, len(p)),
                    False,
                    np.zeros(len(p)),
                )
        if st.name == "rural" and ln > 40:  # utility poles along one side of the road
            ss = np.arange(rng.uniform(0, 20), ln, rng.uniform(35, 50))
            p, t = _at(poly, arcs[e], ss)
            add(
                p + _left(t) * rng.choice([-1.0, 1.0]) * (w / 2 + 2.5),
                rng.uniform(0.12, 0.16, len(p)),
                rng.uniform(7.0, 9.0, len(p)),
                False,
                np.zeros(len(p)),
            )
        # sign posts on the right of each approach to an intersection, facing the traffic
        for j, nd in enumerate((a, b)):
            if deg[nd] < 3 or rng.random() > st.sign_p or ln < 2 * clear[e, j] + 6:
                continue
            s = clear[e, j] + 4.0
            if j == 0:  # arriving at node a means travelling against the polyline direction
                p, t = _at(poly, arcs[e], np.array([s]))
                t = -t
            else:
                p, t = _at(poly, arcs[e], np.array([ln - s]))
            right = -_left(t)
            yaw = math.atan2(-t[0, 1], -t[0, 0])
            add(
                p + right * kerb,
                np.array([0.06]),
                np.array([rng.uniform(2.6, 3.2)]),
                True,
                np.array([yaw]),
            )
        if st.name == "downtown" and sidewalk[e] > 0:  # parking / no-stopping signs mid-block
            ss = np.arange(clear[e, 0] + 12, ln - clear[e, 1] - 12, 45.0)
            if len(ss):
                p, t = _at(poly, arcs[e], ss + 7.0)
                side = rng.choice([-1.0, 1.0], (len(ss), 1))
                yaw = np.arctan2(t[:, 1], t[:, 0]) + np.where(side[:, 0] > 0, 0.0, np.pi)
                add(
                    p + _left(t) * side * kerb,
                    np.full(len(p), 0.05),
                    rng.uniform(2.4, 3.0, len(p)),
                    True,
                    yaw,
                )
    if not xy:
        z = np.zeros(0)
        return Poles(np.zeros((0, 2)), z, z, np.zeros(0, bool), z)
    P = np.concatenate(xy)
    ok = clear_of_road(P, 0.2) & (occ.g.lookup(bld_dist, P) > 1.0)
    ok = _thin(P, 1.0, ok)
    return Poles(
        xy=P[ok].copy(),
        radius_m=np.concatenate(rad)[ok],
        height_m=np.concatenate(hgt)[ok],
        sign=np.concatenate(sign)[ok],
        sign_yaw=np.concatenate(syaw)[ok],
    )


def _car_sizes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    size = np.stack(
        [rng.uniform(3.9, 4.9, n), rng.uniform(1.65, 1.9, n), rng.uniform(1.4, 1.65, n)], -1
    )
    van = rng.random(n) < 0.1
    size[van, 2] = rng.uniform(1.8, 2.1, int(van.sum()))
    palette = np.array(
        [
            [0.9, 0.9, 0.9],
            [0.1, 0.1, 0.1],
            [0.5, 0.5, 0.52],
            [0.7, 0.7, 0.72],
            [0.6, 0.1, 0.1],
            [0.1, 0.2, 0.5],
            [0.2, 0.35, 0.2],
            [0.8, 0.7, 0.5],
        ],
        np.float32,
    )
    colour = palette[rng.integers(0, len(palette), n)] * rng.uniform(0.85, 1.1, (n, 1))
    return size, np.clip(colour, 0, 1).astype(np.float32)


def _make_parked(rng, st, roads, arcs, clear, parking, lots, farms, ground, g):
    """Kerb-side and lot slots; returns (parked Cars, unoccupied slots (xy, yaw))."""
    sx, syaw = [], []
    kind = []  # 0 kerb, 1 lot
    for e in np.flatnonzero(parking):
        poly, ln = roads.polylines[e], arcs[e][-1]
        w = roads.widths_m[e]
        for side in (-1.0, 1.0):
            s = clear[e, 0] + 10.0 + rng.uniform(0, 3)
            ss = []
            while s < ln - clear[e, 1] - 10.0 - 5.0:
                ss.append(s + 2.5)
                s += rng.uniform(5.5, 7.5)
            if not ss:
                continue
            p, t = _at(poly, arcs[e], np.array(ss))
            sx.append(p + _left(t) * side * (w / 2 - 1.05))
            yaw = np.arctan2(t[:, 1], t[:, 0]) + (np.pi if side > 0 else 0.0)
            syaw.append(yaw)
            kind.append(np.zeros(len(ss), np.int64))
    for _, origin, yaw, ln, dp in lots:
        t = np.array([math.cos(yaw), math.sin(yaw)])
        n = _left(t) * math.copysign(1.0, dp)
        depth = abs(dp)
        rows = [2.5, depth - 2.5] if depth >= 17 else [2.5]
        if depth >= 34:
            rows = [2.5, 13.5, 20.5, 31.5]
        for d in rows:
            us = np.arange(2.25, ln - 1.0, 2.5)
            sx.append(origin + us[:, None] * t + d * n)
            syaw.append(np.full(len(us), math.atan2(n[1], n[0])) + rng.choice([0, np.pi], len(us)))
            kind.append(np.ones(len(us), np.int64))
    for yard in farms:
        c = yard.mean(0)
        k = int(rng.integers(1, 3))
        sx.append(c + rng.normal(0, 6.0, (k, 2)))
        syaw.append(rng.uniform(-np.pi, np.pi, k))
        kind.append(np.full(k, 2, np.int64))
    if not sx:
        z = np.zeros(0)
        empty = Cars(np.zeros((0, 2)), z, np.zeros((0, 3)), np.zeros((0, 3), np.float32))
        return empty, (np.zeros((0, 2)), z)
    xy, yaw, kind = np.concatenate(sx), np.concatenate(syaw), np.concatenate(kind)
    size, colour = _car_sizes(rng, len(xy))
    # every corner must lie on the right surface (road for kerb slots, parking for lots)
    c, s = np.cos(yaw), np.sin(yaw)
    ok = np.ones(len(xy), bool)
    for fx, fy in ((0, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        dx, dy = fx * size[:, 0] / 2, fy * size[:, 1] / 2
        corner = xy + np.stack([c * dx - s * dy, s * dx + c * dy], -1)
        cls = g.lookup(ground, corner)
        on_road = np.isin(cls, [_C["road"], _C["marking"]])
        on_lot = np.isin(cls, [_C["parking"], _C["marking"]])
        on_yard = cls == _C["dirt"]
        ok &= np.where(kind == 0, on_road, np.where(kind == 1, on_lot, on_yard))
    occ_p = np.where(kind == 0, st.park_occupancy, np.where(kind == 1, 0.65, 1.0))
    taken = ok & (rng.random(len(xy)) < occ_p)
    spare = ok & ~taken
    cars = Cars(
        xy=xy[taken].copy(),
        yaw=yaw[taken].copy(),
        size_m=size[taken].copy(),
        colour=colour[taken].copy(),
    )
    return cars, (xy[spare], yaw[spare])


def _satellite_cars(rng: np.random.Generator, parked: Cars, spare) -> Cars:
    """About half of the parked cars kept, some moved a few metres, others gone, new ones."""
    n = len(parked.xy)
    u = rng.random(n)
    keep = u < 0.5
    move = (u >= 0.5) & (u < 0.7)
    xy = parked.xy.copy()
    fwd = np.stack([np.cos(parked.yaw), np.sin(parked.yaw)], -1)
    xy[move] += fwd[move] * (rng.choice([-1.0, 1.0], (n, 1)) * rng.uniform(1.5, 4.0, (n, 1)))[move]
    sel = keep | move
    sx, syaw = spare
    n_new = min(len(sx), int(round(0.3 * n)) + (1 if len(sx) else 0))
    pick = np.sort(rng.choice(len(sx), n_new, replace=False)) if n_new else np.zeros(0, np.int64)
    size, colour = _car_sizes(rng, n_new)
    return Cars(
        xy=np.concatenate([xy[sel], sx[pick]]).reshape(-1, 2),
        yaw=np.concatenate([parked.yaw[sel], syaw[pick]]),
        size_m=np.concatenate([parked.size_m[sel], size]).reshape(-1, 3),
        colour=np.concatenate([parked.colour[sel], colour]).reshape(-1, 3).astype(np.float32),
    )


def _oriented(roads: RoadGraph, e: int, forward: bool) -> np.ndarray:
    p = roads.polylines[e]
    return p if forward else p[::-1]


def lane_polyline(poly: np.ndarray, offset_m: float = LANE_OFFSET_M) -> np.ndarray:
    """A polyline shifted `offset_m` to the right of its direction of travel."""
    return poly - _left(_tangents(poly)) * offset_m


def _make_moving(rng, st, roads, arcs, ext) -> MovingCars:
    """Traffic: straight-ahead chains of edges, driven 2 m right of the centre line."""
    E = len(roads.edges)
    inc: list[list[int]] = [[] for _ in range(len(roads.nodes_xy))]
    for e, (a, b) in enumerate(roads.edges):
        inc[a].append(e)
        inc[b].append(e)
    n_cars = int(rng.integers(st.n_moving[0], st.n_moving[1] + 1))
    routes, speeds, phases = [], [], []
    tries = 0
    while len(routes) < n_cars and tries < 20 * n_cars and E:
        tries += 1
        e = int(rng.integers(E))
        fwd = bool(rng.random() < 0.5)
        chain = [_oriented(roads, e, fwd)]
        used = {e}
        target = rng.uniform(150.0, 400.0)
        length = arcs[e][-1]
        while length < target:
            end = chain[-1]
            nd = roads.edges[e][1] if fwd else roads.edges[e][0]
            t_in = end[-1] - end[-3] if len(end) > 2 else end[-1] - end[0]
            best, best_ang, best_f = None, math.radians(35), True
            for o in inc[nd]:
                if o in used:
                    continue
                of = roads.edges[o][0] == nd
                q = _oriented(roads, o, of)
                t_out = q[2] - q[0] if len(q) > 2 else q[-1] - q[0]
                ang = abs(math.atan2(t_in[0] * t_out[1] - t_in[1] * t_out[0], t_in @ t_out))
                if ang < best_ang:
                    best, best_ang, best_f = o, ang, of
            if best is None:
                break
            e, fwd = best, best_f
            used.add(e)
            chain.append(_oriented(roads, e, fwd)[1:])
            length += arcs[e][-1]
        route = np.concatenate(chain)
        if length < 40.0:
            continue
        lane = lane_polyline(route)
        if np.any(np.abs(lane) > ext - 2):
            continue
        routes.append(lane)
        speeds.append(rng.uniform(5.0, 12.0))
        phases.append(rng.uniform(0, 2 * length))
    size, colour = _car_sizes(rng, len(routes))
    return MovingCars(
        routes_xy=routes,
        speed_mps=np.asarray(speeds, np.float64),
        phase_m=np.asarray(phases, np.float64),
        size_m=size,
        colour=colour,
    )


# ============================================================================ summary
def town_summary(town: Town) -> dict:
    """JSON-ready counts and measures of a town (for world.json)."""
    roads = town.roads
    deg = node_degrees(roads)
    fp_area = float(sum(abs(_signed_area(f)) for f in town.buildings.footprints))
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
        "road_length_m": float(sum(_arc(p)[-1] for p in roads.polylines)),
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

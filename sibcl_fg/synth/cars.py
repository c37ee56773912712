"""Cars of a town: parked cars in the outer 2 m of streets with parking lanes, in parking lots
and on farm yards; the satellite's own set of parked cars (about half the same, some moved,
others gone, new ones); moving traffic on straight-ahead chains of edges."""

from __future__ import annotations

import math

import numpy as np

from sibcl_fg.synth.blocks import Lot
from sibcl_fg.synth.geom2d import at_arc, left_normal
from sibcl_fg.synth.raster import Grid
from sibcl_fg.synth.roads import StreetNet, lane_polyline
from sibcl_fg.synth.styles import Style
from sibcl_fg.synth.world import CLASSES, Cars, MovingCars, RoadGraph

Slots = tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]
"""Parking slot groups: (centres (n, 2), headings (n,), kinds (n,): 0 kerb, 1 lot, 2 yard)."""


def _car_sizes(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(size (n, 3) m: length, width, height; colour (n, 3) RGB) of n cars, 1 in 10 a van."""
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


def make_parked(
    rng: np.random.Generator,
    st: Style,
    net: StreetNet,
    lots: list[Lot],
    farms: list[np.ndarray],
    ground: np.ndarray,
    g: Grid,
) -> tuple[Cars, tuple[np.ndarray, np.ndarray]]:
    """Kerb-side and lot slots; returns (parked Cars, unoccupied slots (xy, yaw))."""
    slots: Slots = ([], [], [])
    _kerb_slots(rng, net, slots)
    _lot_slots(rng, lots, slots)
    _yard_slots(rng, farms, slots)
    sx, syaw, kind = slots
    if not sx:
        z = np.zeros(0)
        empty = Cars(np.zeros((0, 2)), z, np.zeros((0, 3)), np.zeros((0, 3), np.float32))
        return empty, (np.zeros((0, 2)), z)
    xy, yaw, kinds = np.concatenate(sx), np.concatenate(syaw), np.concatenate(kind)
    size, colour = _car_sizes(rng, len(xy))
    ok = _on_their_surface(xy, yaw, kinds, size, ground, g)
    occ_p = np.where(kinds == 0, st.park_occupancy, np.where(kinds == 1, 0.65, 1.0))
    taken = ok & (rng.random(len(xy)) < occ_p)
    spare = ok & ~taken
    cars = Cars(
        xy=xy[taken].copy(),
        yaw=yaw[taken].copy(),
        size_m=size[taken].copy(),
        colour=colour[taken].copy(),
    )
    return cars, (xy[spare], yaw[spare])


def _kerb_slots(rng: np.random.Generator, net: StreetNet, slots: Slots) -> None:
    """Slots 5.5-7.5 m apart along both sides of each street with parking lanes, 10 m clear
    of the crossing roads, facing the traffic of their side."""
    sx, syaw, kind = slots
    roads, arcs, clear = net.roads, net.arcs, net.clear
    for e in np.flatnonzero(net.parking):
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
            p, t = at_arc(poly, arcs[e], np.array(ss))
            sx.append(p + left_normal(t) * side * (w / 2 - 1.05))
            yaw = np.arctan2(t[:, 1], t[:, 0]) + (np.pi if side > 0 else 0.0)
            syaw.append(yaw)
            kind.append(np.zeros(len(ss), np.int64))


def _lot_slots(rng: np.random.Generator, lots: list[Lot], slots: Slots) -> None:
    """Slots 2.5 m apart in the stall rows of each lot, nose in or out at random."""
    sx, syaw, kind = slots
    for _, origin, yaw, ln, dp in lots:
        t = np.array([math.cos(yaw), math.sin(yaw)])
        n = left_normal(t) * math.copysign(1.0, dp)
        depth = abs(dp)
        rows = [2.5, depth - 2.5] if depth >= 17 else [2.5]
        if depth >= 34:
            rows = [2.5, 13.5, 20.5, 31.5]
        for d in rows:
            us = np.arange(2.25, ln - 1.0, 2.5)
            sx.append(origin + us[:, None] * t + d * n)
            syaw.append(np.full(len(us), math.atan2(n[1], n[0])) + rng.choice([0, np.pi], len(us)))
            kind.append(np.ones(len(us), np.int64))


def _yard_slots(rng: np.random.Generator, farms: list[np.ndarray], slots: Slots) -> None:
    """One or two cars anywhere on each farm yard."""
    sx, syaw, kind = slots
    for yard in farms:
        c = yard.mean(0)
        k = int(rng.integers(1, 3))
        sx.append(c + rng.normal(0, 6.0, (k, 2)))
        syaw.append(rng.uniform(-np.pi, np.pi, k))
        kind.append(np.full(k, 2, np.int64))


def _on_their_surface(
    xy: np.ndarray,
    yaw: np.ndarray,
    kind: np.ndarray,
    size: np.ndarray,
    ground: np.ndarray,
    g: Grid,
) -> np.ndarray:
    """(n,) bool: the centre and every corner lie on the slot's surface (road for kerb
    slots, parking for lots, dirt for yards; markings count as road and parking)."""
    c, s = np.cos(yaw), np.sin(yaw)
    ok = np.ones(len(xy), bool)
    for fx, fy in ((0, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        dx, dy = fx * size[:, 0] / 2, fy * size[:, 1] / 2
        corner = xy + np.stack([c * dx - s * dy, s * dx + c * dy], -1)
        cls = g.lookup(ground, corner)
        on_road = np.isin(cls, [CLASSES["road"], CLASSES["marking"]])
        on_lot = np.isin(cls, [CLASSES["parking"], CLASSES["marking"]])
        on_yard = cls == CLASSES["dirt"]
        ok &= np.where(kind == 0, on_road, np.where(kind == 1, on_lot, on_yard))
    return ok


def satellite_cars(
    rng: np.random.Generator, parked: Cars, spare: tuple[np.ndarray, np.ndarray]
) -> Cars:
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
    """The polyline of edge e in the direction of travel."""
    p = roads.polylines[e]
    return p if forward else p[::-1]


def make_moving(
    rng: np.random.Generator, st: Style, roads: RoadGraph, arcs: list[np.ndarray], ext: float
) -> MovingCars:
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
        route, length = _straight_route(rng, roads, arcs, inc)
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


def _straight_route(
    rng: np.random.Generator, roads: RoadGraph, arcs: list[np.ndarray], inc: list[list[int]]
) -> tuple[np.ndarray, float]:
    """(centre-line polyline, length m): from a random edge and direction, edges chained at
    each node by the straightest unused continuation (within 35 deg) up to 150-400 m."""
    e = int(rng.integers(len(roads.edges)))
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
    return np.concatenate(chain), length

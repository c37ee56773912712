"""The town's blocks: land use (field parcels, the core's background), the placement raster
taken by the streets, and parking lots along the street frontages."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sibcl_fg.synth.geom2d import rect, rot2
from sibcl_fg.synth.raster import Grid, Occupancy
from sibcl_fg.synth.roads import StreetNet
from sibcl_fg.synth.styles import TownContext
from sibcl_fg.synth.world import CLASSES


class Lot(NamedTuple):
    """A parking lot; its stalls are laid out from ``origin`` (the street-side corner)."""

    poly: np.ndarray  # (4, 2) the lot rectangle
    origin: np.ndarray  # (2,) street-side corner
    yaw: float  # rad, along the street
    length: float  # m, along the street
    depth: float  # m, away from the street, signed: negative to the right of the heading


def land_use(
    rng: np.random.Generator,
    g: Grid,
    img: np.ndarray,
    ext: float,
    half: float,
    angle: float,
    style: str,
) -> list[np.ndarray]:
    """Field parcels over the extent and the core's background; returns the parcel polygons."""
    R = rot2(angle)
    parcels = []
    span = ext * 1.5
    u = -span
    classes = np.array(
        [CLASSES["field"], CLASSES["grass"], CLASSES["dirt"], CLASSES["field"]], np.uint8
    )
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
        g.fill(img, [core], CLASSES["grass"])
    elif style == "downtown":
        g.fill(img, [core], CLASSES["sidewalk"])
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
                    g.fill(img, [poly], CLASSES["grass"] if roll < 0.28 else CLASSES["dirt"])
                v += dv
            u += du
    return parcels


def street_occupancy(net: StreetNet, ext: float) -> Occupancy:
    """The placement raster with the streets taken: road, curbs, sidewalks and 0.2 m more."""
    occ = Occupancy(ext)
    widths, curb, sidewalk = net.widths, net.curb, net.sidewalk
    for e in range(net.n_edges):
        occ.g.stroke(occ.img, [net.polys[e]], 1, widths[e] + 2 * (curb[e] + sidewalk[e]) + 0.4)
    for c, r, e in net.bulbs:
        occ.g.disc(occ.img, c, r + curb[e] + sidewalk[e] + 0.2, 1)
    return occ


def place_parking_lots(ctx: TownContext, net: StreetNet, occ: Occupancy) -> list[Lot]:
    """Parking lots on free frontage of long core streets (downtown and suburb only)."""
    cfg, rng, half = ctx.cfg, ctx.rng, ctx.half
    widths, curb, sidewalk, clear, arcs = net.widths, net.curb, net.sidewalk, net.clear, net.arcs
    lots: list[Lot] = []
    area = (cfg.size_m / 500) ** 2
    n_lots = {"downtown": round(5 * area) + 1, "suburb": round(2 * area) + 1}.get(cfg.style, 0)
    core_edges = [e for e in range(net.n_edges) if net.in_core[e] and arcs[e][-1] > 60.0]
    tries = 0
    while len(lots) < n_lots and core_edges and tries < 60:
        tries += 1
        e = core_edges[int(rng.integers(len(core_edges)))]
        side = rng.choice([-1.0, 1.0])
        ln, dp = rng.uniform(30.0, 50.0), rng.choice([17.0, 34.0])
        s_lo = clear[e, 0] + 5 + ln / 2
        s = rng.uniform(s_lo, max(s_lo + 1, arcs[e][-1] - clear[e, 1] - 5 - ln / 2))
        p, t, n, yaw = net.frontage(e, side, s)
        setback = widths[e] / 2 + curb[e] + sidewalk[e] + 0.6
        c = p + n * (setback + dp / 2)
        poly = rect(c, ln, dp, yaw)
        if np.any(np.abs(poly) > half - 2) or not occ.free(poly):
            continue
        occ.add(poly, 1.0)
        # stalls are laid out from the street-side edge of the lot (origin), depth along n
        origin = p + n * setback - t * ln / 2
        lots.append(Lot(poly, origin, yaw, ln, dp if side > 0 else -dp))
    return lots

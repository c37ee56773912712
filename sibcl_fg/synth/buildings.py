"""Buildings on the town's blocks: rows along the street frontages, infill of the block
interiors (downtown and suburb), farms with their yards (rural).

Placement uses the occupancy raster: a building goes only where the ground is free (never on
road, sidewalk or parking, never overlapping), and takes its footprint plus a gap.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sibcl_fg.synth.geom2d import footprint, rect, rot2
from sibcl_fg.synth.raster import Occupancy
from sibcl_fg.synth.roads import StreetNet
from sibcl_fg.synth.styles import TownContext


@dataclass
class Site:
    """What is built on the blocks: footprints (counter-clockwise), heights, farm yards."""

    occ: Occupancy
    half: float  # m, half side of the core
    ext: float  # m, half side of the extent
    footprints: list[np.ndarray] = field(default_factory=list)
    heights: list[float] = field(default_factory=list)
    farms: list[np.ndarray] = field(default_factory=list)  # farm yards (dirt)

    def try_building(
        self, poly: np.ndarray, h: float, gap: float, in_core_only: bool = True
    ) -> bool:
        """Build ``poly`` (``h`` m tall, ``gap`` m kept free around it) if the ground is free."""
        if in_core_only and np.any(np.abs(poly) > self.half):
            return False
        if np.any(np.abs(poly) > self.ext - 2) or not self.occ.free(poly):
            return False
        self.occ.add(poly, gap)
        self.footprints.append(poly)
        self.heights.append(h)
        return True


def place_buildings(ctx: TownContext, net: StreetNet, occ: Occupancy) -> Site:
    """Every building of the town (and, rural, the farm yards)."""
    site = Site(occ, ctx.half, ctx.ext)
    if ctx.cfg.style in ("downtown", "suburb"):
        dt = ctx.cfg.style == "downtown"
        for e in range(net.n_edges):
            if not net.in_core[e]:
                continue
            for side in (-1.0, 1.0):
                _frontage_row(ctx, net, site, e, side, dt)
        _infill(ctx, site, net.angle, dt)
    if ctx.cfg.style == "rural":
        _farms(ctx, net, site)
    return site


def _frontage_row(
    ctx: TownContext, net: StreetNet, site: Site, e: int, side: float, dt: bool
) -> None:
    """Buildings along one side of edge ``e``: downtown a closed row of tall blocks at the
    sidewalk, suburb houses set back in gardens; a footprint that does not fit is tried 35 %
    shallower, then skipped 3 m."""
    rng, clear, arcs = ctx.rng, net.clear, net.arcs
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
        p, t, n, yaw = net.frontage(e, side, s + fw / 2)
        setback = net.widths[e] / 2 + net.curb[e] + net.sidewalk[e] + front
        h = (10.0 + 20.0 * rng.beta(1.6, 2.6)) if dt else rng.uniform(4.5, 9.0)
        lp = 0.2 if dt else 0.4
        ok = False
        for shrink in (1.0, 0.65):
            c = p + n * (setback + dp * shrink / 2)
            poly = footprint(rng, c, fw, dp * shrink, yaw, lp)
            if site.try_building(poly, h, 1.0 if dt else 2.5):
                ok = True
                break
        s += (fw + gap) if ok else 3.0


def _infill(ctx: TownContext, site: Site, angle: float, dt: bool) -> None:
    """Buildings tried at random points of the core, aligned with the street grid."""
    rng, half = ctx.rng, ctx.half
    n_try = int(ctx.cfg.size_m**2 / (50.0 if dt else 400.0))
    for _ in range(n_try):
        c = rng.uniform(-half, half, 2)
        if dt:
            fw, dp = rng.uniform(10, 30), rng.uniform(10, 30)
            h = 10.0 + 20.0 * rng.beta(1.6, 2.6)
        else:
            fw, dp = rng.uniform(8, 13), rng.uniform(8, 12)
            h = rng.uniform(4.5, 9.0)
        yaw = angle + rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.03)
        site.try_building(footprint(rng, c, fw, dp, yaw, 0.25), h, 1.0 if dt else 3.0)


def _farms(ctx: TownContext, net: StreetNet, site: Site) -> None:
    """Two to four farms: a dirt yard set back from a long road, a house and barns on it."""
    rng, half, ext, arcs = ctx.rng, ctx.half, ctx.ext, net.arcs
    n_farms = int(rng.integers(2, 5))
    cand = [e for e in range(net.n_edges) if arcs[e][-1] > 80.0]
    tries = 0
    while len(site.farms) < n_farms and cand and tries < 60:
        tries += 1
        e = cand[int(rng.integers(len(cand)))]
        side = rng.choice([-1.0, 1.0])
        s = rng.uniform(30.0, arcs[e][-1] - 30.0)
        p, t, n, yaw = net.frontage(e, side, s)
        ly, dy = rng.uniform(35, 60), rng.uniform(30, 50)
        c = p + n * (net.widths[e] / 2 + 12.0 + dy / 2)
        yard = rect(c, ly, dy, yaw)
        if np.any(np.abs(yard) > ext - 10) or not site.occ.free(yard):
            continue
        if np.all(np.abs(c) > half) and rng.random() < 0.7:
            continue  # farms mostly in the core
        site.farms.append(yard)
        _farm_buildings(ctx, site, c, yaw, ly, dy)
        site.occ.add(yard, 0.0)


def _farm_buildings(
    ctx: TownContext, site: Site, c: np.ndarray, yaw: float, ly: float, dy: float
) -> None:
    """A house (k = 0) and up to two barns in the yard centred at ``c``, 8 tries each."""
    rng, ext, occ = ctx.rng, ctx.ext, site.occ
    nb = int(rng.integers(1, 4))
    for k in range(nb):
        for _ in range(8):
            off = rng.uniform(-0.3, 0.3, 2) * [ly, dy]
            bl, bd = (
                (rng.uniform(9, 14), rng.uniform(8, 11))
                if k == 0
                else (rng.uniform(14, 28), rng.uniform(9, 16))
            )
            poly = footprint(rng, c + rot2(yaw) @ off, bl, bd, yaw, 0.3 if k == 0 else 0)
            if np.all(np.abs(poly) < ext - 5) and occ.free(poly):
                occ.add(poly, 3.0)
                site.footprints.append(poly)
                site.heights.append(rng.uniform(4.0, 6.5) if k == 0 else rng.uniform(3.5, 6.5))
                break

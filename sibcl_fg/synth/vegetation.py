"""Trees of a town: street rows (tree pits downtown, front gardens in the suburb, stretches
of country road), garden, courtyard and farm trees, hedgerows along field parcels, a few
scattered over the margin fields. None on the road: trunks keep clear of road and curb
classes, canopies of walls, and no two trunks are closer than 3 m."""

from __future__ import annotations

import numpy as np

from sibcl_fg.synth.buildings import Site
from sibcl_fg.synth.geom2d import at_arc, left_normal, thin_points
from sibcl_fg.synth.raster import Surface
from sibcl_fg.synth.roads import StreetNet
from sibcl_fg.synth.styles import TownContext
from sibcl_fg.synth.world import CLASSES, Trees


def _tree_params(
    rng: np.random.Generator, n: int, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(trunk radius, trunk height, canopy radius, canopy half height) of ``n`` trees, m."""
    canopy = rng.uniform(1.8, 4.5, n) * scale
    return (
        rng.uniform(0.12, 0.3, n) * np.sqrt(scale),
        rng.uniform(1.8, 3.5, n),
        canopy,
        canopy * rng.uniform(0.7, 1.1, n),
    )


def make_trees(
    ctx: TownContext, net: StreetNet, site: Site, parcels: list[np.ndarray], surface: Surface
) -> Trees:
    """Every tree of the town (candidates drawn in a fixed order, then filtered)."""
    pts = _street_trees(ctx, net)
    pts += _yard_trees(ctx, site, parcels)
    # a few scattered trees in the margin fields
    rng, half, ext = ctx.rng, ctx.half, ctx.ext
    n_m = int((2 * ext) ** 2 / 20000)
    m = rng.uniform(-ext, ext, (n_m, 2))
    pts.append(m[np.any(np.abs(m) > half, axis=1)])
    xy = np.concatenate([p.reshape(-1, 2) for p in pts]) if pts else np.zeros((0, 2))
    n = len(xy)
    tr, th, cr, ch = _tree_params(rng, n)
    # never on road: trunk clear of road and curb classes; canopy clear of walls
    ok = surface.clear_of_road(xy, 1.0) & (surface.wall_distance(xy) > 0.6 * cr + 0.5)
    cls = surface.ground_class(xy)
    ok &= np.isin(cls, [CLASSES["grass"], CLASSES["sidewalk"], CLASSES["field"], CLASSES["dirt"]])
    keep = thin_points(xy, 3.0, ok)  # no two trunks closer than 3 m
    return Trees(
        xy=xy[keep].copy(),
        trunk_radius_m=tr[keep],
        trunk_height_m=th[keep],
        canopy_radius_m=cr[keep],
        canopy_half_height_m=ch[keep],
    )


def _street_trees(ctx: TownContext, net: StreetNet) -> list[np.ndarray]:
    """Candidate trunks along the streets."""
    rng, st, style = ctx.rng, ctx.style, ctx.cfg.style
    roads, arcs, clear = net.roads, net.arcs, net.clear
    pts: list[np.ndarray] = []
    for e in range(net.n_edges):
        w = roads.widths_m[e]
        if style == "rural":
            if rng.random() < 0.35 and arcs[e][-1] > 60:  # a tree row along part of the road
                s0 = rng.uniform(0, arcs[e][-1] * 0.5)
                ss = np.arange(s0, min(arcs[e][-1], s0 + rng.uniform(80, 250)), rng.uniform(7, 10))
                side = rng.choice([-1.0, 1.0])
                p, t = at_arc(roads.polylines[e], arcs[e], ss)
                pts.append(p + left_normal(t) * side * (w / 2 + rng.uniform(3.5, 5.0)))
            continue
        if not net.in_core[e] or rng.random() > st.street_tree_p:
            continue
        step = rng.uniform(9.0, 14.0) if style == "suburb" else rng.uniform(12.0, 18.0)
        ss = np.arange(clear[e, 0] + 5, arcs[e][-1] - clear[e, 1] - 5, step)
        if len(ss) == 0:
            continue
        p, t = at_arc(roads.polylines[e], arcs[e], ss)
        for side in (-1.0, 1.0):
            if style == "suburb":  # in the front gardens just behind the sidewalk
                off = w / 2 + net.curb[e] + net.sidewalk[e] + 1.5
            else:  # tree pits at the outer edge of the sidewalk
                off = w / 2 + net.curb[e] + net.sidewalk[e] - 1.0
            keep = rng.random(len(ss)) < 0.8
            pts.append((p + left_normal(t) * side * off + rng.normal(0, 0.2, p.shape))[keep])
    return pts


def _yard_trees(ctx: TownContext, site: Site, parcels: list[np.ndarray]) -> list[np.ndarray]:
    """Candidate trunks in gardens (suburb), courtyards (downtown) or along field parcels and
    around farms (rural)."""
    rng, style = ctx.rng, ctx.cfg.style
    pts: list[np.ndarray] = []
    if style == "suburb":
        for fp in site.footprints:
            for _ in range(int(rng.integers(1, 5))):
                c = fp.mean(0) + rng.normal(0, 12.0, 2)
                pts.append(c[None])
    elif style == "downtown":
        n = int(ctx.cfg.size_m**2 / 8000)
        pts.append(rng.uniform(-ctx.half, ctx.half, (n, 2)))
    else:
        for poly in parcels:
            if rng.random() < 0.15:  # a hedgerow along one parcel edge
                k = int(rng.integers(4))
                a, b = poly[k], poly[(k + 1) % 4]
                ln = np.linalg.norm(b - a)
                ss = np.arange(3, ln - 3, rng.uniform(6, 9))
                pts.append(a + (b - a) * (ss / ln)[:, None] + rng.normal(0, 0.3, (len(ss), 2)))
        for yard in site.farms:
            c = yard.mean(0)
            pts.append(c + rng.normal(0, 20.0, (int(rng.integers(3, 9)), 2)))
    return pts

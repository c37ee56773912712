"""The ground class raster of a town, drawn with cv2 at ``cfg.ground_res_m`` over the extent.

Layers, each over the last: land use (fields, the core's background), farm yards, parking lots
and the paved ground under buildings; the street cross-sections (sidewalk, dirt shoulders on
country roads, curb ring, asphalt, turning circles); markings (dashed centre line, edge or
parking-lane lines, crosswalks at some intersections) and parking stall lines.
"""

from __future__ import annotations

import math

import numpy as np

from sibcl_fg.synth.blocks import Lot, land_use
from sibcl_fg.synth.buildings import Site
from sibcl_fg.synth.geom2d import at_arc, left_normal, rect
from sibcl_fg.synth.raster import Grid
from sibcl_fg.synth.roads import StreetNet
from sibcl_fg.synth.styles import CURB_WIDTH_M, PARKING_LANE_M, Style, TownContext
from sibcl_fg.synth.world import CLASSES


def paint_ground(
    ctx: TownContext, net: StreetNet, lots: list[Lot], site: Site
) -> tuple[np.ndarray, Grid, list[np.ndarray]]:
    """(ground class raster, its grid, the land-use parcels)."""
    cfg, ext = ctx.cfg, ctx.ext
    res = cfg.ground_res_m
    n_px = int(round(2 * ext / res))
    g = Grid(-ext, ext, res, n_px)
    ground = np.empty((n_px, n_px), np.uint8)
    ground[:] = CLASSES["grass"]
    parcels = land_use(ctx.rng, g, ground, ext, ctx.half, net.angle, cfg.style)
    g.fill(ground, site.farms, CLASSES["dirt"])
    g.fill(ground, [lot.poly for lot in lots], CLASSES["parking"])
    g.fill(ground, site.footprints, CLASSES["sidewalk"])  # paved under the buildings (prisms)
    _paint_cross_sections(g, ground, net, res, ctx.style.curbs)
    line_w = max(0.15, res)
    _paint_markings(ctx.rng, g, ground, net, ctx.style, line_w)
    _paint_stalls(g, ground, lots, line_w)
    return ground, g, parcels


def _paint_cross_sections(
    g: Grid, ground: np.ndarray, net: StreetNet, res: float, curbs: bool
) -> None:
    """Sidewalk, curb ring and asphalt bands of every edge (ring widths >= 1 px each side)."""
    widths, curb, sidewalk, polys = net.widths, net.curb, net.sidewalk, net.polys
    groups: dict[tuple[float, float, float], list[int]] = {}
    for e in range(net.n_edges):
        groups.setdefault((float(widths[e]), float(curb[e]), float(sidewalk[e])), []).append(e)

    def px(m: float) -> int:  # round half up (0.3 m at 0.2 m is 2 px, not 1)
        return max(1, int(math.floor(m / res + 0.5 + 1e-6)))

    bands = sorted(groups.items())
    for (w, cb, sw), es in bands:
        if sw > 0:
            th = px(w) + 2 * px(cb) + 2 * px(sw)
            g.stroke(ground, [polys[e] for e in es], CLASSES["sidewalk"], 0, th_px=th)
    for c, r, e in net.bulbs:
        if sidewalk[e] > 0:
            g.disc(ground, c, r + curb[e] + sidewalk[e], CLASSES["sidewalk"])
    if not curbs:  # dirt shoulders along country roads
        for (w, _, _), es in bands:
            g.stroke(ground, [polys[e] for e in es], CLASSES["dirt"], 0, th_px=px(w) + 2 * px(0.8))
    for (w, cb, _), es in bands:
        if cb > 0:
            g.stroke(ground, [polys[e] for e in es], CLASSES["curb"], 0, th_px=px(w) + 2 * px(cb))
    for c, r, e in net.bulbs:
        if curb[e] > 0:
            g.disc(ground, c, r + max(CURB_WIDTH_M, res), CLASSES["curb"])
    # asphalt (margin edges of curb styles have no curb)
    for (w, _, _), es in bands:
        g.stroke(ground, [polys[e] for e in es], CLASSES["road"], 0, th_px=px(w))
    for c, r, _ in net.bulbs:
        g.disc(ground, c, r, CLASSES["road"])


def _paint_markings(
    rng: np.random.Generator,
    g: Grid,
    ground: np.ndarray,
    net: StreetNet,
    st: Style,
    line_w: float,
) -> None:
    """Dashed centre lines, edge lines (or parking-lane lines) and crosswalks."""
    dashes: list[np.ndarray] = []
    edge_lines: list[np.ndarray] = []
    cross_polys: list[np.ndarray] = []
    cw_node = rng.random(len(net.roads.nodes_xy)) < st.crosswalk_p
    dash_len, period = (3.0, 9.0) if st.curbs else (4.5, 12.0)
    for e in range(net.n_edges):
        span = _marked_span(net, e)
        if span is None:
            continue
        s0, s1 = span
        starts = np.arange(s0 + rng.uniform(0, period - dash_len), s1 - dash_len, period)
        for d0 in starts:
            pts, _ = at_arc(net.polys[e], net.arcs[e], np.linspace(d0, d0 + dash_len, 4))
            dashes.append(pts)
        edge_lines += _edge_lines(net, e, s0, s1)
        cross_polys += _crosswalks(net, e, cw_node)
    g.stroke(ground, dashes, CLASSES["marking"], line_w, simplify=False)
    g.stroke(ground, edge_lines, CLASSES["marking"], line_w)
    g.fill(ground, cross_polys, CLASSES["crosswalk"])


def _marked_span(net: StreetNet, e: int) -> tuple[float, float] | None:
    """Arc lengths (s0, s1) of edge ``e`` between which it has markings: 4 m short of where
    crossing roads end, 9 m short of a turning circle; None when under 3 m are left."""
    a, b = net.roads.edges[e]
    clear, deg = net.clear, net.deg
    ln = net.arcs[e][-1]
    s0, s1 = (
        clear[e, 0] + (4.0 if clear[e, 0] > 0 else 0.0),
        ln - clear[e, 1] - (4.0 if clear[e, 1] > 0 else 0.0),
    )
    if net.bulbs and any(be == e for _, _, be in net.bulbs):
        if deg[b] == 1:
            s1 -= 9.0
        if deg[a] == 1:
            s0 += 9.0
    if s1 - s0 < 3.0:
        return None
    return s0, s1


def _edge_lines(net: StreetNet, e: int, s0: float, s1: float) -> list[np.ndarray]:
    """The two edge lines of edge ``e`` (parking-lane lines on streets with parking)."""
    ss = np.arange(s0, s1, 1.0)
    ss = np.append(ss, s1)
    pts, tg = at_arc(net.polys[e], net.arcs[e], ss)
    off = net.widths[e] / 2 - (PARKING_LANE_M + 0.1 if net.parking[e] else 0.3)
    return [pts + left_normal(tg) * side * off for side in (-1.0, 1.0)]


def _crosswalks(net: StreetNet, e: int, cw_node: np.ndarray) -> list[np.ndarray]:
    """Crosswalk stripes of edge ``e`` at its ends on intersections that have crosswalks."""
    clear, widths = net.clear, net.widths
    ln = net.arcs[e][-1]
    out = []
    for j, nd in enumerate(net.roads.edges[e]):
        if not cw_node[nd] or net.deg[nd] < 3 or ln < 2 * (clear[e].max() + 8):
            continue
        sc = clear[e, j] + 1.5 if j == 0 else ln - clear[e, j] - 1.5
        p, t = at_arc(net.polys[e], net.arcs[e], np.array([sc]))
        yaw = math.atan2(t[0, 1], t[0, 0])
        for lat in np.arange(-widths[e] / 2 + 0.75, widths[e] / 2 - 0.5, 1.0):
            out.append(rect(p[0] + left_normal(t[0]) * lat, 3.0, 0.5, yaw))
    return out


def _paint_stalls(g: Grid, ground: np.ndarray, lots: list[Lot], line_w: float) -> None:
    """Stall lines of the parking lots: rows of 2.5 m bays, 5 m deep."""
    stall_lines = []
    for _, origin, yaw, ln, dp in lots:
        t = np.array([math.cos(yaw), math.sin(yaw)])
        n = left_normal(t) * math.copysign(1.0, dp)
        depth = abs(dp)
        rows = [(0.0, 5.0), (depth - 5.0, depth)] if depth >= 17 else [(0.0, 5.0)]
        if depth >= 34:
            rows = [(0.0, 5.0), (11.0, 16.0), (18.0, 23.0), (29.0, 34.0)]
        for d0, d1 in rows:
            for u in np.arange(1.0, ln - 0.9, 2.5):
                stall_lines.append(np.array([origin + t * u + n * d0, origin + t * u + n * d1]))
    g.stroke(ground, stall_lines, CLASSES["marking"], line_w, simplify=False)

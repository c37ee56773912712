"""The road graph of a town: street crossings become nodes, streets are split into edges, and
each edge gets its cross-section (road | curb | sidewalk | frontage).

Planarisation: crossings within ``merge_m`` of each other are one node; every street is split
at its crossings into edges sampled every <= 1 m whose ends blend onto the node centres;
short dead-end stubs (overshoots of T-junctions) are pruned, repeatedly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sibcl_fg.synth.geom2d import arc_lengths, at_arc, left_normal, resample, tangents
from sibcl_fg.synth.streets import Street, street_layout
from sibcl_fg.synth.styles import CURB_WIDTH_M, LANE_OFFSET_M, TownContext
from sibcl_fg.synth.world import RoadGraph

Crossing = tuple[int, float, np.ndarray]
"""(street index, arc length along that street, point) of one street crossing another."""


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
    arc_a, arc_b = arc_lengths(a), arc_lengths(b)
    out = []
    for i, j in zip(ia, ib, strict=True):
        ta, ub = tt[i, j], uu[i, j]
        pt = p[i] + ta * r[i]
        la = arc_a[sa[i]] + ta * (arc_a[sa[i] + 1] - arc_a[sa[i]])
        lb = arc_b[sb[j]] + ub * (arc_b[sb[j] + 1] - arc_b[sb[j]])
        out.append((float(la), float(lb), pt))
    return out


def _crossings(polys: list[np.ndarray]) -> list[Crossing]:
    """Every crossing of two streets, as consecutive pairs (one entry per street)."""
    n = len(polys)
    boxes = [(p.min(0), p.max(0)) for p in polys]
    hits: list[Crossing] = []
    for i in range(n):
        for j in range(i + 1, n):
            if np.any(boxes[i][0] > boxes[j][1] + 1) or np.any(boxes[j][0] > boxes[i][1] + 1):
                continue
            for la, lb, pt in _seg_hits(polys[i], polys[j]):
                hits.append((i, la, pt))
                hits.append((j, lb, pt))
    return hits


def _cluster_crossings(hits: list[Crossing], merge_m: float) -> tuple[list[np.ndarray], np.ndarray]:
    """Crossing points within ``merge_m`` of a node's running mean join that node; returns
    the node centres and the node of each crossing entry."""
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
    return centres, hit_node


def _street_stops(
    poly: np.ndarray, arc: np.ndarray, crossings: list[tuple[float, int]], nodes: list[np.ndarray]
) -> list[tuple[float, int]]:
    """(arc length, node) along one street: its start, its crossings, its end, without
    consecutive repeats. An end within 1 m of a node is that node, else a new node (appended
    to ``nodes``)."""
    lst = sorted(crossings)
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
    return dedup


def _edge_polyline(
    poly: np.ndarray, arc: np.ndarray, s0: float, s1: float, n0: np.ndarray, n1: np.ndarray
) -> np.ndarray:
    """The street between arc lengths s0 and s1, its ends snapped onto the node centres n0,
    n1 (blended over 10 m: no kinks), sampled every <= 1 m."""
    inner = (arc > s0 + 0.5) & (arc < s1 - 0.5)
    p0, _ = at_arc(poly, arc, np.array([s0]))
    p1, _ = at_arc(poly, arc, np.array([s1]))
    sub = np.concatenate([p0, poly[inner], p1])
    sub = resample(sub, 1.0)
    sa = arc_lengths(sub)
    ln = sa[-1]
    blend = min(10.0, ln / 3)
    w0 = np.clip(1 - sa / blend, 0, 1)[:, None]
    w1 = np.clip(1 - (ln - sa) / blend, 0, 1)[:, None]
    sub = sub + w0 * (n0 - sub[0]) + w1 * (n1 - sub[-1])
    return resample(sub, 1.0)


def _split_streets(
    polys: list[np.ndarray], hits: list[Crossing], hit_node: np.ndarray, nodes: list[np.ndarray]
) -> tuple[list[tuple[int, int]], list[np.ndarray], list[int]]:
    """Edges (node pairs), their polylines and the street of each (``nodes`` grows by the
    street ends that are no crossing)."""
    per_street: list[list[tuple[float, int]]] = [[] for _ in range(len(polys))]
    for h, (si, la, _) in enumerate(hits):
        per_street[si].append((la, int(hit_node[h])))
    edges: list[tuple[int, int]] = []
    epolys: list[np.ndarray] = []
    street_of: list[int] = []
    for si, poly in enumerate(polys):
        arc = arc_lengths(poly)
        stops = _street_stops(poly, arc, per_street[si], nodes)
        for (s0, k0), (s1, k1) in zip(stops[:-1], stops[1:], strict=True):
            if s1 - s0 < 1.0 or k0 == k1:
                continue
            edges.append((k0, k1))
            epolys.append(_edge_polyline(poly, arc, s0, s1, nodes[k0], nodes[k1]))
            street_of.append(si)
    return edges, epolys, street_of


def _prune_stubs(
    edges: list[tuple[int, int]], epolys: list[np.ndarray], n_nodes: int, stub_m: float
) -> np.ndarray:
    """(E,) bool, the edges kept once dead-end stubs shorter than ``stub_m`` (overshoots of
    T-junctions) are removed, repeatedly; an isolated edge (dead end at both ends) stays."""
    alive = np.ones(len(edges), bool)
    while True:
        deg = np.zeros(n_nodes, np.int64)
        for e, (a, b) in enumerate(edges):
            if alive[e]:
                deg[a] += 1
                deg[b] += 1
        kill = [
            e
            for e, (a, b) in enumerate(edges)
            if alive[e]
            and (deg[a] == 1 or deg[b] == 1)
            and arc_lengths(epolys[e])[-1] < stub_m
            and not (deg[a] == 1 and deg[b] == 1)
        ]
        if not kill:
            return alive
        alive[kill] = False


def planarise(
    streets: list[Street], merge_m: float = 6.0, stub_m: float = 15.0
) -> tuple[np.ndarray, list[tuple[int, int]], list[np.ndarray], list[int]]:
    """Crossings -> nodes, streets split into edges; returns (nodes, edges, polys, street_of)."""
    polys = [s.poly for s in streets]
    hits = _crossings(polys)
    nodes, hit_node = _cluster_crossings(hits, merge_m)
    edges, epolys, street_of = _split_streets(polys, hits, hit_node, nodes)
    alive = _prune_stubs(edges, epolys, len(nodes), stub_m)
    # only the nodes of kept edges remain, renumbered in order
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


def lane_polyline(poly: np.ndarray, offset_m: float = LANE_OFFSET_M) -> np.ndarray:
    """A polyline shifted `offset_m` to the right of its direction of travel."""
    return poly - left_normal(tangents(poly)) * offset_m


# ============================================================================ the street network
@dataclass
class StreetNet:
    """A town's road graph with the cross-section of each edge (per-edge arrays, (E,))."""

    roads: RoadGraph
    angle: float  # rad, the angle of the street grid
    deg: np.ndarray  # (nodes,) edge ends at each node
    clear: np.ndarray  # (E, 2) m, see edge_clearances_m
    arcs: list[np.ndarray]  # arc lengths of each edge polyline
    in_core: np.ndarray  # bool, the edge lies mostly inside the core
    sidewalk: np.ndarray  # m, sidewalk width (0: none)
    curb: np.ndarray  # m, curb width (0: none)
    parking: np.ndarray  # bool, the edge has parking lanes
    bulbs: list[tuple[np.ndarray, float, int]]  # (centre, radius m, edge): cul-de-sac ends

    @property
    def widths(self) -> np.ndarray:
        """(E,) m, road width of each edge."""
        return self.roads.widths_m

    @property
    def polys(self) -> list[np.ndarray]:
        """Edge polylines (1 m sampling)."""
        return self.roads.polylines

    @property
    def n_edges(self) -> int:
        return len(self.roads.edges)

    def frontage(self, e: int, side: float, s: float) -> tuple[np.ndarray, ...]:
        """At arc length ``s`` of edge ``e``: point, tangent, normal towards ``side`` (+1
        left, -1 right) and heading (rad)."""
        p, t = at_arc(self.polys[e], self.arcs[e], np.array([s]))
        return p[0], t[0], left_normal(t[0]) * side, math.atan2(t[0, 1], t[0, 0])


def build_street_net(ctx: TownContext) -> StreetNet:
    """The town's streets planarised into a graph, with cross-sections and turning circles."""
    st, half = ctx.style, ctx.half
    streets, angle = street_layout(ctx)
    nodes, edges, polys, street_of = planarise(streets)
    widths = np.array([streets[s].width for s in street_of], np.float64)
    roads = RoadGraph(nodes_xy=nodes, edges=edges, polylines=polys, widths_m=widths)
    deg = node_degrees(roads)
    in_core = np.array(
        [np.mean(np.all(np.abs(p) <= half + 5.0, axis=1)) > 0.5 for p in polys], bool
    )
    bulbs = []  # (centre, radius) turning circles at cul-de-sac ends
    for e, (a, b) in enumerate(edges):
        if streets[street_of[e]].bulb:
            for nd in (a, b):
                if deg[nd] == 1:
                    bulbs.append((nodes[nd], 9.0, e))
    return StreetNet(
        roads=roads,
        angle=angle,
        deg=deg,
        clear=edge_clearances_m(roads),
        arcs=[arc_lengths(p) for p in polys],
        in_core=in_core,
        sidewalk=np.where(in_core & st.curbs, st.sidewalk_m, 0.0),
        curb=np.where(in_core & st.curbs, CURB_WIDTH_M, 0.0),
        parking=in_core & st.parking & (widths >= 10.5),
        bulbs=bulbs,
    )

"""Routes of the drives over a town's road graph: random walks on its drivable part (turns at
intersections, no immediate U-turns, edges inside the town core) and the driven lane path,
right of the centre line with cubic Bezier connectors that cut the corners inside junctions.
"""

from __future__ import annotations

import math

import numpy as np

from sibcl_fg.synth.geom2d import arc_lengths, at_arc
from sibcl_fg.synth.roads import edge_clearances_m, lane_polyline, node_degrees
from sibcl_fg.synth.world import Town


class RouteGraph:
    """Adjacency of the drivable part of a town's road graph."""

    def __init__(self, town: Town) -> None:
        roads = town.roads
        self.roads = roads
        self.deg = node_degrees(roads)
        self.clear = edge_clearances_m(roads)
        self.arcs = [arc_lengths(p) for p in roads.polylines]
        xmin, ymin, xmax, ymax = town.extent
        ext_half = min(-xmin, -ymin, xmax, ymax)
        core = float(town.extras.get("core_half_m", town.config.size_m / 2))
        allowed = min(core + 10.0, ext_half - 2.0)
        ok = np.array([np.all(np.abs(p) <= allowed) for p in roads.polylines], bool)
        if not ok.any():
            ok[:] = True
        self.uturns = False
        core2 = self._two_core(ok)
        if core2.any():
            ok = core2
        else:  # a tree-like network: keep its largest component, U-turn at dead ends
            self.uturns = True
            ok = self._largest_component(ok)
        self.ok = ok
        self.inc: list[list[int]] = [[] for _ in range(len(roads.nodes_xy))]
        for e, (a, b) in enumerate(roads.edges):
            if ok[e]:
                self.inc[a].append(e)
                if b != a:
                    self.inc[b].append(e)

    def _two_core(self, ok: np.ndarray) -> np.ndarray:
        ok = ok.copy()
        while True:
            deg = np.zeros(len(self.roads.nodes_xy), np.int64)
            for e, (a, b) in enumerate(self.roads.edges):
                if ok[e]:
                    deg[a] += 1
                    deg[b] += 1
            kill = [
                e
                for e, (a, b) in enumerate(self.roads.edges)
                if ok[e] and (deg[a] < 2 or deg[b] < 2)
            ]
            if not kill:
                return ok
            ok[kill] = False

    def _largest_component(self, ok: np.ndarray) -> np.ndarray:
        n = len(self.roads.nodes_xy)
        parent = list(range(n))

        def find(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for e, (a, b) in enumerate(self.roads.edges):
            if ok[e]:
                parent[find(a)] = find(b)
        length: dict[int, float] = {}
        for e, (a, _) in enumerate(self.roads.edges):
            if ok[e]:
                r = find(a)
                length[r] = length.get(r, 0.0) + self.arcs[e][-1]
        best = max(sorted(length), key=lambda r: length[r])
        return np.array([ok[e] and find(a) == best for e, (a, _) in enumerate(self.roads.edges)])

    def oriented(self, e: int, fwd: bool) -> np.ndarray:
        """The polyline of edge ``e`` in the direction of travel."""
        p = self.roads.polylines[e]
        return p if fwd else p[::-1]

    def end_node(self, e: int, fwd: bool) -> int:
        """The node edge ``e`` ends at in the direction of travel."""
        a, b = self.roads.edges[e]
        return b if fwd else a

    def _dir(self, e: int, fwd: bool, at_end: bool) -> np.ndarray:
        p = self.oriented(e, fwd)
        arc = self.arcs[e] if fwd else self.arcs[e][-1] - self.arcs[e][::-1]
        L = arc[-1]
        s = (max(L - 5.0, 0.0), L) if at_end else (0.0, min(5.0, L))
        q, _ = at_arc(p, arc, np.array(s))
        d = q[1] - q[0]
        return d / max(np.linalg.norm(d), 1e-9)

    def walk(
        self, rng: np.random.Generator, length_m: float, start: tuple[int, bool]
    ) -> list[tuple[int, bool]]:
        """A random route from ``start`` (edge, forward) at least ``length_m`` long."""
        route = [start]
        total = self.arcs[start[0]][-1]
        return self.extend(rng, route, total, length_m)

    def extend(
        self,
        rng: np.random.Generator,
        route: list[tuple[int, bool]],
        total: float,
        length_m: float,
    ) -> list[tuple[int, bool]]:
        """Continue ``route`` (``total`` m long) at random, straight on preferred, until it is
        ``length_m`` long; U-turns only at dead ends."""
        while total < length_m:
            e, fwd = route[-1]
            nd = self.end_node(e, fwd)
            t_in = self._dir(e, fwd, True)
            cands, angs = [], []
            for o in self.inc[nd]:
                a, b = self.roads.edges[o]
                for ofwd in (True, False):
                    if (a if ofwd else b) != nd:
                        continue
                    if o == e and ofwd != fwd:
                        continue  # the same street back: a U-turn
                    t_out = self._dir(o, ofwd, False)
                    ang = math.atan2(t_in[0] * t_out[1] - t_in[1] * t_out[0], float(t_in @ t_out))
                    cands.append((o, ofwd))
                    angs.append(abs(ang))
            angs_a = np.asarray(angs)
            keep = angs_a < math.radians(125)
            if keep.any():
                cands = [c for c, k in zip(cands, keep, strict=True) if k]
                angs_a = angs_a[keep]
            if not cands:
                cands, angs_a = [(e, not fwd)], np.array([math.pi])  # dead end: U-turn
            w = np.where(angs_a < math.radians(30), 1.0, 0.8)
            pick = int(rng.choice(len(cands), p=w / w.sum()))
            route.append(cands[pick])
            total += self.arcs[cands[pick][0]][-1]
        return route


def _connector(p0, t0, p3, t3) -> np.ndarray:
    """Cubic Bezier from p0 (heading t0) to p3 (heading t3), cutting the corner."""
    chord = float(np.linalg.norm(p3 - p0))
    cross = t0[0] * t3[1] - t0[1] * t3[0]
    theta = abs(math.atan2(cross, float(t0 @ t3)))
    c1 = c2 = None
    if theta > math.radians(150):  # U-turn: a half circle
        L = 4.0 / 3.0 * max(chord, 3.0) / 2
        c1, c2 = p0 + L * t0, p3 - L * t3
    elif theta > 0.2:
        A = np.stack([t0, t3], -1)
        if abs(np.linalg.det(A)) > 1e-6:
            a, b = np.linalg.solve(A, p3 - p0)
            if a > 0.3 and b > 0.3:
                k = 4.0 / 3.0 * math.tan(theta / 4) / math.tan(theta / 2)
                c1, c2 = p0 + k * a * t0, p3 - k * b * t3
    if c1 is None:
        L = chord / 3 if theta <= 0.2 else 0.4 * chord
        c1, c2 = p0 + L * t0, p3 - L * t3
    n = max(4, int(math.ceil(chord / 0.2)) + 1)
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c1 + 3 * (1 - u) * u**2 * c2 + u**3 * p3


def lane_path(
    g: RouteGraph, route: list[tuple[int, bool]], offset: float
) -> tuple[np.ndarray, np.ndarray]:
    """The driven polyline and, per route transition, the arc length where its turn starts."""
    pieces: list[np.ndarray] = []
    turn_at: list[float] = []  # raw arc length where the connector into route[k+1] begins
    total = 0.0
    prev_end = prev_dir = None
    for e, fwd in route:
        poly = g.oriented(e, fwd)
        arc = arc_lengths(poly)
        L = arc[-1]
        c0, c1 = g.clear[e] if fwd else g.clear[e][::-1]
        n0, n1 = g.roads.edges[e] if fwd else g.roads.edges[e][::-1]
        # 2 m at joints; 6 m before dead ends (room for a U-turn)
        tr0 = max(c0, 6.0 if g.deg[n0] == 1 else 2.0)
        tr1 = max(c1, 6.0 if g.deg[n1] == 1 else 2.0)
        if L - tr0 - tr1 < 1.0:
            f = max(L - 1.0, 0.0) / max(tr0 + tr1, 1e-9)
            tr0, tr1 = tr0 * f, tr1 * f
        lane = lane_polyline(poly, offset)
        inner = (arc > tr0) & (arc < L - tr1)
        q0, _ = at_arc(lane, arc, np.array([tr0]))
        q1, _ = at_arc(lane, arc, np.array([L - tr1]))
        seg = np.concatenate([q0, lane[inner], q1])
        d0 = seg[min(2, len(seg) - 1)] - seg[0]
        d1 = seg[-1] - seg[max(len(seg) - 3, 0)]
        d0 /= max(np.linalg.norm(d0), 1e-9)
        d1 /= max(np.linalg.norm(d1), 1e-9)
        if prev_end is not None:
            con = _connector(prev_end, prev_dir, seg[0], d0)
            turn_at.append(total)
            pieces.append(con[1:-1])
            total += float(arc_lengths(np.concatenate([[prev_end], con[1:-1], [seg[0]]]))[-1])
        pieces.append(seg)
        total += float(arc_lengths(seg)[-1])
        prev_end, prev_dir = seg[-1], d1
    path = np.concatenate(pieces)
    return path, np.asarray(turn_at)

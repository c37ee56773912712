"""Street furniture of a town: street lights (alternating sides, both sides downtown),
utility poles along country roads, sign posts on the right of each approach to an
intersection facing the traffic, and parking / no-stopping signs mid-block downtown.

Everything stands at the sidewalk edge (0.7 m behind the curb) or 2.5 m off a road without
sidewalk, clear of the road, 1 m from walls and 1 m from each other.
"""

from __future__ import annotations

import math

import numpy as np

from sibcl_fg.synth.geom2d import at_arc, left_normal, thin_points
from sibcl_fg.synth.raster import Surface
from sibcl_fg.synth.roads import StreetNet
from sibcl_fg.synth.styles import Style
from sibcl_fg.synth.world import Poles


class _PoleSet:
    """Poles collected group by group, in the order they are drawn."""

    def __init__(self) -> None:
        self.xy: list[np.ndarray] = []
        self.rad: list[np.ndarray] = []
        self.hgt: list[np.ndarray] = []
        self.sign: list[np.ndarray] = []
        self.syaw: list[np.ndarray] = []

    def add(self, p: np.ndarray, r: np.ndarray, h: np.ndarray, s: bool, yaw: np.ndarray) -> None:
        """A group of poles at ``p`` with radius ``r``, height ``h``, sign flag and sign yaw."""
        self.xy.append(p.reshape(-1, 2))
        self.rad.append(np.broadcast_to(r, len(p)).astype(np.float64))
        self.hgt.append(np.broadcast_to(h, len(p)).astype(np.float64))
        self.sign.append(np.full(len(p), s))
        self.syaw.append(np.broadcast_to(yaw, len(p)).astype(np.float64))

    def poles(self, surface: Surface) -> Poles:
        """The poles that stand clear of the road, 1 m from walls and 1 m from each other."""
        if not self.xy:
            z = np.zeros(0)
            return Poles(np.zeros((0, 2)), z, z, np.zeros(0, bool), z)
        P = np.concatenate(self.xy)
        ok = surface.clear_of_road(P, 0.2) & (surface.wall_distance(P) > 1.0)
        ok = thin_points(P, 1.0, ok)
        return Poles(
            xy=P[ok].copy(),
            radius_m=np.concatenate(self.rad)[ok],
            height_m=np.concatenate(self.hgt)[ok],
            sign=np.concatenate(self.sign)[ok],
            sign_yaw=np.concatenate(self.syaw)[ok],
        )


def make_poles(rng: np.random.Generator, st: Style, net: StreetNet, surface: Surface) -> Poles:
    """Every pole and sign post of the town, edge by edge."""
    out = _PoleSet()
    for e in range(net.n_edges):
        w = net.widths[e]
        kerb = w / 2 + net.curb[e] + 0.7 if net.sidewalk[e] > 0 else w / 2 + 2.5
        _street_lights(rng, st, net, e, kerb, out)
        _utility_poles(rng, st, net, e, out)
        _sign_posts(rng, st, net, e, kerb, out)
        _midblock_signs(rng, st, net, e, kerb, out)
    return out.poles(surface)


def _street_lights(
    rng: np.random.Generator, st: Style, net: StreetNet, e: int, kerb: float, out: _PoleSet
) -> None:
    """Street lights at the sidewalk edge, alternating sides (both sides downtown)."""
    if not (st.light_spacing_m > 0 and net.sidewalk[e] > 0):
        return
    ln = net.arcs[e][-1]
    ss = np.arange(net.clear[e, 0] + 3, ln - net.clear[e, 1] - 3, st.light_spacing_m / 2)
    if not len(ss):
        return
    p, t = at_arc(net.polys[e], net.arcs[e], ss)
    side = np.where(np.arange(len(ss)) % 2 == 0, 1.0, -1.0)[:, None]
    if st.name == "downtown":
        side = np.concatenate([side, -side])
        p, t = np.concatenate([p, p]), np.concatenate([t, t])
    out.add(
        p + left_normal(t) * side * kerb,
        rng.uniform(0.1, 0.15, len(p)),
        rng.uniform(6.0, 9.0, len(p)),
        False,
        np.zeros(len(p)),
    )


def _utility_poles(
    rng: np.random.Generator, st: Style, net: StreetNet, e: int, out: _PoleSet
) -> None:
    """Utility poles along one side of a country road (longer than 40 m)."""
    ln = net.arcs[e][-1]
    if not (st.name == "rural" and ln > 40):
        return
    w = net.widths[e]
    ss = np.arange(rng.uniform(0, 20), ln, rng.uniform(35, 50))
    p, t = at_arc(net.polys[e], net.arcs[e], ss)
    out.add(
        p + left_normal(t) * rng.choice([-1.0, 1.0]) * (w / 2 + 2.5),
        rng.uniform(0.12, 0.16, len(p)),
        rng.uniform(7.0, 9.0, len(p)),
        False,
        np.zeros(len(p)),
    )


def _sign_posts(
    rng: np.random.Generator, st: Style, net: StreetNet, e: int, kerb: float, out: _PoleSet
) -> None:
    """Sign posts on the right of each approach to an intersection, facing the traffic."""
    poly, ln, clear = net.polys[e], net.arcs[e][-1], net.clear
    for j, nd in enumerate(net.roads.edges[e]):
        if net.deg[nd] < 3 or rng.random() > st.sign_p or ln < 2 * clear[e, j] + 6:
            continue
        s = clear[e, j] + 4.0
        if j == 0:  # arriving at node a means travelling against the polyline direction
            p, t = at_arc(poly, net.arcs[e], np.array([s]))
            t = -t
        else:
            p, t = at_arc(poly, net.arcs[e], np.array([ln - s]))
        right = -left_normal(t)
        yaw = math.atan2(-t[0, 1], -t[0, 0])
        out.add(
            p + right * kerb,
            np.array([0.06]),
            np.array([rng.uniform(2.6, 3.2)]),
            True,
            np.array([yaw]),
        )


def _midblock_signs(
    rng: np.random.Generator, st: Style, net: StreetNet, e: int, kerb: float, out: _PoleSet
) -> None:
    """Parking / no-stopping signs every 45 m along downtown sidewalks."""
    if not (st.name == "downtown" and net.sidewalk[e] > 0):
        return
    ln = net.arcs[e][-1]
    ss = np.arange(net.clear[e, 0] + 12, ln - net.clear[e, 1] - 12, 45.0)
    if not len(ss):
        return
    p, t = at_arc(net.polys[e], net.arcs[e], ss + 7.0)
    side = rng.choice([-1.0, 1.0], (len(ss), 1))
    yaw = np.arctan2(t[:, 1], t[:, 0]) + np.where(side[:, 0] > 0, 0.0, np.pi)
    out.add(
        p + left_normal(t) * side * kerb,
        np.full(len(p), 0.05),
        rng.uniform(2.4, 3.0, len(p)),
        True,
        yaw,
    )

"""Plane geometry of the town generator: polylines, polygons, corner fillets, point thinning.

Polylines are ``(M, 2)`` float64 arrays in the town's local metres (x east, y north); arc
lengths are cumulative from the first point. Every function is pure (``footprint`` draws from
the generator it is given, nothing else does).
"""

from __future__ import annotations

import math

import numpy as np


def rot2(a: float) -> np.ndarray:
    """2x2 rotation by ``a`` rad (counter-clockwise)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s], [s, c]])


def arc_lengths(poly: np.ndarray) -> np.ndarray:
    """(M,) cumulative arc length (m) of a polyline, 0 at its first point."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def resample(poly: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Uniform arc-length resampling with spacing <= step (end points kept)."""
    poly = np.asarray(poly, np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-9])
    poly = poly[keep]
    arc = arc_lengths(poly)
    n = max(1, int(math.ceil(arc[-1] / step - 1e-9)))
    s = np.linspace(0.0, arc[-1], n + 1)
    return np.stack([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])], -1)


def at_arc(poly: np.ndarray, arc: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents at arc lengths s (clamped) along a polyline."""
    s = np.clip(np.asarray(s, np.float64), 0.0, arc[-1])
    i = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(poly) - 2)
    seg = poly[i + 1] - poly[i]
    ln = np.maximum(np.linalg.norm(seg, axis=-1), 1e-12)
    f = (s - arc[i]) / ln
    return poly[i] + f[..., None] * seg, seg / ln[..., None]


def tangents(poly: np.ndarray) -> np.ndarray:
    """(M, 2) unit tangents of a polyline (central differences)."""
    t = np.gradient(poly, axis=0)
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)


def left_normal(t: np.ndarray) -> np.ndarray:
    """Directions ``t`` (..., 2) turned 90 deg to the left."""
    return np.stack([-t[..., 1], t[..., 0]], -1)


def signed_area(poly: np.ndarray) -> float:
    """Shoelace area (m^2) of a polygon, positive when counter-clockwise."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def ccw(poly: np.ndarray) -> np.ndarray:
    """The polygon in counter-clockwise order."""
    return poly if signed_area(poly) > 0 else poly[::-1].copy()


def rect(c: np.ndarray, length: float, width: float, yaw: float) -> np.ndarray:
    """Counter-clockwise rectangle: `length` along heading `yaw`, `width` across."""
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [length / 2, width / 2]
    return local @ rot2(yaw).T + c


def footprint(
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
    return ccw(local @ rot2(yaw).T + c)


def fillet(way: np.ndarray, radius: float, step: float = 0.5) -> np.ndarray:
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
        n1 = left_normal(d1) * math.copysign(1.0, theta)
        centre = p1 + n1 * r
        a0 = math.atan2(p1[1] - centre[1], p1[0] - centre[0])
        n = max(2, int(math.ceil(r * abs(theta) / step)) + 1)
        ang = a0 + np.linspace(0.0, theta, n)
        out.extend(centre + r * np.stack([np.cos(ang), np.sin(ang)], -1))
    out.append(way[-1])
    return resample(np.asarray(out), 1.0)


def bezier2(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, n: int = 400) -> np.ndarray:
    """``n`` points of the quadratic Bezier curve with control points p0, p1, p2."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def clip_run(poly: np.ndarray, half: float) -> np.ndarray | None:
    """The longest run of consecutive points inside the square |x|, |y| <= half."""
    inside = np.all(np.abs(poly) <= half, axis=1)
    if not inside.any():
        return None
    d = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = int(np.argmax(ends - starts))
    run = poly[starts[k] : ends[k]]
    return run if len(run) >= 2 else None


def thin_points(xy: np.ndarray, min_d: float, ok: np.ndarray | None = None) -> np.ndarray:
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

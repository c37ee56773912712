"""Vehicle drives through a generated town: routes, smooth lane paths, speed profiles, poses.

`generate_drives(town, n_drives, cfg)` makes drives that

* follow random walks over the road graph (turns at intersections, no immediate U-turns,
  restricted to edges inside the town core so that 250 m satellite patches around every pose
  stay inside the world); drives after the first start on a street of the first one, so drives
  of one town re-visit each other's streets;
* keep to the right lane (`lane_offset_m` right of the centre line) and turn at intersections
  on cubic Bezier arcs that cut the corner inside the junction (curvature limited), the whole
  path then smoothed (continuous curvature);
* have a speed profile 0..`max_speed_mps` bounded by `max_lat_acc_mps2` in curves and by
  `max_acc_mps2` in acceleration and braking, with stops of `stop_s` seconds before some
  intersections (chance `stop_prob`);
* carry the vehicle pose: yaw = heading of the path tangent (OXTS: 0 = east, CCW), roll and
  pitch from a plane through the four wheel contacts (wheelbase 2.7 m, track 1.6 m), position
  = ground contact point + R @ (0, 0, IMU_HEIGHT_M).

`Drive.pose_at(t)` evaluates the continuous trajectory at any world time (vectorised; used
for per-point LiDAR times). The trajectory is analytic in time: arc length s(t) is piecewise
quadratic (constant acceleration between 0.25 m knots), the path and the attitude are C1 cubic
Hermite splines in s. `velocity_at`, `acceleration_at` and `angular_rate_at` are central
finite differences of that trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sibcl_fg.data.calib import IMU_HEIGHT_M
from sibcl_fg.synth.geom2d import arc_lengths, at_arc
from sibcl_fg.synth.roads import edge_clearances_m, lane_polyline, node_degrees
from sibcl_fg.synth.world import TOWN_STYLES, Town

WHEELBASE_M = 2.7  # m
TRACK_M = 1.6  # m
PATH_DS_M = 0.25  # m, knot spacing of the path splines
SUSPENSION_SIGMA_M = 0.75  # m, smoothing of the terrain seen by the body along the path
PATH_SMOOTH_SIGMA_M = 1.0  # m, smoothing of the lane path (continuous curvature)


@dataclass
class DriveConfig:
    """How drives move. Physical fields carry their unit."""

    n_frames: int = 300
    rate_hz: float = 10.0  # Hz, frame rate
    max_speed_mps: float = 15.0  # m/s
    max_lat_acc_mps2: float = 2.5  # m/s^2, limits the speed in curves
    max_acc_mps2: float = 2.0  # m/s^2, acceleration and braking
    stop_prob: float = 0.3  # chance to stop before an intersection
    stop_s: tuple[float, float] = (2.0, 6.0)  # s, range of stop durations
    lane_offset_m: float = 2.0  # m right of the centre line
    seed: int = 0


# ============================================================================ rotations
def _euler_to_R(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), (M, 3, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty((len(roll), 3, 3))
    R[:, 0, 0] = cy * cp
    R[:, 0, 1] = cy * sp * sr - sy * cr
    R[:, 0, 2] = cy * sp * cr + sy * sr
    R[:, 1, 0] = sy * cp
    R[:, 1, 1] = sy * sp * sr + cy * cr
    R[:, 1, 2] = sy * sp * cr - cy * sr
    R[:, 2, 0] = -sp
    R[:, 2, 1] = cp * sr
    R[:, 2, 2] = cp * cr
    return R


def _R_to_euler(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pitch = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 0, 0], R[:, 1, 0]))
    return np.arctan2(R[:, 2, 1], R[:, 2, 2]), pitch, np.arctan2(R[:, 1, 0], R[:, 0, 0])


def _hermite(y: np.ndarray, dy: np.ndarray, ds: float, s: np.ndarray) -> np.ndarray:
    """C1 cubic Hermite interpolation of knots y (K, ...) with slopes dy at uniform spacing ds."""
    k_max = len(y) - 2
    q = np.clip(s / ds, 0.0, k_max + 1.0)
    k = np.minimum(np.floor(q).astype(np.int64), k_max)
    u = q - k
    u2, u3 = u * u, u * u * u
    shape = (-1,) + (1,) * (y.ndim - 1)
    h00 = (2 * u3 - 3 * u2 + 1).reshape(shape)
    h10 = (u3 - 2 * u2 + u).reshape(shape)
    h01 = (-2 * u3 + 3 * u2).reshape(shape)
    h11 = (u3 - u2).reshape(shape)
    return h00 * y[k] + h10 * ds * dy[k] + h01 * y[k + 1] + h11 * ds * dy[k + 1]


def _gauss_smooth(y: np.ndarray, sigma_samples: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with linear extrapolation at both ends."""
    if sigma_samples <= 0 or len(y) < 3:
        return y.copy()
    r = int(math.ceil(3 * sigma_samples))
    x = np.arange(-r, r + 1)
    w = np.exp(-0.5 * (x / sigma_samples) ** 2)
    w /= w.sum()
    y2 = y.reshape(len(y), -1)
    d0 = y2[1] - y2[0]
    d1 = y2[-1] - y2[-2]
    pre = y2[0] - d0 * np.arange(r, 0, -1)[:, None]
    post = y2[-1] + d1 * np.arange(1, r + 1)[:, None]
    yp = np.concatenate([pre, y2, post])
    out = np.stack([np.convolve(yp[:, j], w, mode="valid") for j in range(y2.shape[1])], -1)
    return out.reshape(y.shape)


# ============================================================================ trajectory
@dataclass
class DrivePath:
    """The continuous trajectory: knots along arc length and a constant-acceleration clock."""

    ds: float  # m, knot spacing
    knots: np.ndarray  # (K, 6): x, y, ground z, roll, pitch, yaw (unwrapped)
    slopes: np.ndarray  # (K, 6): d/ds of the knots
    seg_t: np.ndarray  # (S,) s, path time at the start of each clock segment
    seg_s: np.ndarray  # (S,) m, arc length at the start
    seg_v: np.ndarray  # (S,) m/s, speed at the start
    seg_a: np.ndarray  # (S,) m/s^2, constant acceleration within the segment
    t_offset: float  # s, world time = path time + t_offset
    imu_height_m: float = IMU_HEIGHT_M

    @property
    def t_range(self) -> tuple[float, float]:
        """World-time interval covered by the trajectory."""
        end = self.seg_t[-1] if len(self.seg_t) else 0.0
        return self.t_offset, self.t_offset + float(end)

    def s_v(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tp = np.clip(np.asarray(t_s, np.float64) - self.t_offset, 0.0, self.seg_t[-1])
        i = np.clip(np.searchsorted(self.seg_t, tp, side="right") - 1, 0, len(self.seg_t) - 2)
        tau = tp - self.seg_t[i]
        s = self.seg_s[i] + self.seg_v[i] * tau + 0.5 * self.seg_a[i] * tau * tau
        return s, self.seg_v[i] + self.seg_a[i] * tau

    def poses(self, t_s: np.ndarray) -> np.ndarray:
        s, _ = self.s_v(t_s)
        st = _hermite(self.knots, self.slopes, self.ds, s)
        R = _euler_to_R(st[:, 3], st[:, 4], st[:, 5])
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, :3] = R
        T[:, 0, 3] = st[:, 0]
        T[:, 1, 3] = st[:, 1]
        T[:, 2, 3] = st[:, 2]
        T[:, :3, 3] += R[:, :, 2] * self.imu_height_m
        return T


@dataclass
class Drive:
    """One recording: frame times and IMU poses, plus the continuous trajectory behind them."""

    name: str
    timestamps_s: np.ndarray  # (N,) s, world clock
    T_imu2enu: np.ndarray  # (N, 4, 4) float64, frame poses
    speed_mps: np.ndarray  # (N,) m/s, forward speed
    path: DrivePath | None = field(default=None, repr=False)
    route_edges: list[int] = field(default_factory=list)  # RoadGraph edge indices driven
    stops_s: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) world t

    _FD_H = 0.005  # s, finite-difference step

    def pose_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 4, 4) T_imu2enu at world times t_s (valid in [t0 - 0.1, t_end + 0.1])."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        if self.path is not None:
            return self.path.poses(t)
        return _interp_frames(self.timestamps_s, self.T_imu2enu, t)

    def velocity_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) m/s, world-frame (ENU) velocity of the IMU."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        h = self._FD_H
        return (self.pose_at(t + h)[:, :3, 3] - self.pose_at(t - h)[:, :3, 3]) / (2 * h)

    def acceleration_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) m/s^2, world-frame (ENU) kinematic acceleration of the IMU (no gravity)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        h = 2 * self._FD_H
        p0 = self.pose_at(t - h)[:, :3, 3]
        p1 = self.pose_at(t)[:, :3, 3]
        p2 = self.pose_at(t + h)[:, :3, 3]
        return (p2 - 2 * p1 + p0) / (h * h)

    def angular_rate_at(self, t_s: np.ndarray) -> np.ndarray:
        """(M, 3) rad/s, body-frame angular rate (R^T dR/dt = [w]x)."""
        t = np.atleast_1d(np.asarray(t_s, np.float64)).ravel()
        h = self._FD_H
        Ra = self.pose_at(t - h)[:, :3, :3]
        Rb = self.pose_at(t + h)[:, :3, :3]
        M = np.einsum("nji,njk->nik", Ra, Rb)
        w = 0.5 * np.stack(
            [M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1
        )
        sin = np.linalg.norm(w, axis=1, keepdims=True)
        cos = (np.trace(M, axis1=1, axis2=2)[:, None] - 1) / 2
        ang = np.arctan2(sin, cos)
        scale = np.where(sin > 1e-12, ang / np.maximum(sin, 1e-300), 1.0)
        return w * scale / (2 * h)


def _interp_frames(ts: np.ndarray, T: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Fallback pose interpolation between frames (linear position and Euler angles)."""
    roll, pitch, yaw = _R_to_euler(T[:, :3, :3])
    yaw = np.unwrap(yaw)
    f = [np.interp(t, ts, v) for v in (roll, pitch, yaw)]
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = _euler_to_R(*f)
    for j in range(3):
        out[:, j, 3] = np.interp(t, ts, T[:, j, 3])
    return out


# ============================================================================ routes
class _Graph:
    """Adjacency of the drivable part of a town's road graph."""

    def __init__(self, town: Town):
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
        p = self.roads.polylines[e]
        return p if fwd else p[::-1]

    def end_node(self, e: int, fwd: bool) -> int:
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
        route = [start]
        total = self.arcs[start[0]][-1]
        return self.extend(rng, route, total, length_m)

    def extend(self, rng, route, total, length_m):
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


def _lane_path(g: _Graph, route: list[tuple[int, bool]], offset: float):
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


def _resample_ds(poly: np.ndarray, ds: float) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poly, axis=0), axis=1) > 1e-6])
    poly = poly[keep]
    arc = arc_lengths(poly)
    s = np.arange(0.0, arc[-1], ds)
    return np.stack([np.interp(s, arc, poly[:, 0]), np.interp(s, arc, poly[:, 1])], -1)


def _attitude(town: Town, xy: np.ndarray, yaw: np.ndarray, ds: float) -> np.ndarray:
    """(K, 3): ground z, roll, pitch from a plane through the 4 wheel contacts, suspended."""
    f = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    lft = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
    hb, ht = WHEELBASE_M / 2, TRACK_M / 2
    z = {}
    for name, a, b in (("fl", hb, ht), ("fr", hb, -ht), ("rl", -hb, ht), ("rr", -hb, -ht)):
        p = xy + a * f + b * lft
        z[name] = town.terrain.height(p[:, 0], p[:, 1]).astype(np.float64)
    z0 = 0.25 * (z["fl"] + z["fr"] + z["rl"] + z["rr"])
    gx = ((z["fl"] + z["fr"]) - (z["rl"] + z["rr"])) / (2 * WHEELBASE_M)
    gy = ((z["fl"] + z["rl"]) - (z["fr"] + z["rr"])) / (2 * TRACK_M)
    sm = _gauss_smooth(np.stack([z0, gx, gy], -1), SUSPENSION_SIGMA_M / ds)
    z0, gx, gy = sm[:, 0], sm[:, 1], sm[:, 2]
    pitch = -np.arctan(gx)
    roll = np.arcsin(gy / np.sqrt(1 + gx * gx + gy * gy))
    return np.stack([z0, roll, pitch], -1)


def _speed_profile(
    kappa: np.ndarray,
    v_cruise: np.ndarray,
    stops: np.ndarray,
    v0: float,
    cfg: DriveConfig,
    ds: float,
) -> np.ndarray:
    k = np.abs(kappa)
    r = int(round(1.0 / ds))  # look 1 m around for the tightest curvature
    kmax = k.copy()
    for sh in range(1, r + 1):
        kmax[sh:] = np.maximum(kmax[sh:], k[:-sh])
        kmax[:-sh] = np.maximum(kmax[:-sh], k[sh:])
    # 5 % margin: terrain and spline interpolation add a little to the planned v^2 kappa
    vlim = np.minimum(v_cruise, np.sqrt(0.95 * cfg.max_lat_acc_mps2 / np.maximum(kmax, 1e-9)))
    vlim[stops] = 0.0
    v = vlim.copy()
    v[0] = min(v0, vlim[0])
    two_a_ds = 2 * cfg.max_acc_mps2 * ds
    vl = vlim.tolist()
    out = v.tolist()
    for i in range(1, len(out)):
        out[i] = min(vl[i], math.sqrt(out[i - 1] ** 2 + two_a_ds))
    for i in range(len(out) - 2, -1, -1):
        out[i] = min(out[i], math.sqrt(out[i + 1] ** 2 + two_a_ds))
    return np.asarray(out)


def _build(town, g, route, cfg, rng, need_s):
    """Path knots, clock segments and stop times for a route (None if too short)."""
    raw, turn_at = _lane_path(g, route, cfg.lane_offset_m)
    ds = PATH_DS_M
    xy = _resample_ds(raw, ds)
    raw_len = float(arc_lengths(raw)[-1])
    xy = _gauss_smooth(xy, PATH_SMOOTH_SIGMA_M / ds)
    xy = _resample_ds(xy, ds)
    K = len(xy)
    if K < 8:
        return None
    scale = (K - 1) * ds / max(raw_len, 1e-9)
    tg = np.gradient(xy, axis=0)
    yaw = np.unwrap(np.arctan2(tg[:, 1], tg[:, 0]))
    kappa = np.gradient(yaw) / ds
    # cruise speed per route piece, stops before some intersections
    bounds = np.concatenate([[0.0], turn_at * scale, [np.inf]])
    s_k = np.arange(K) * ds
    piece = np.clip(np.searchsorted(bounds, s_k, side="right") - 1, 0, len(route) - 1)
    cruise = rng.uniform(0.65, 1.0, len(route)) * cfg.max_speed_mps
    v_cruise = cruise[piece]
    stops = []
    for k, s_turn in enumerate(turn_at * scale):
        nd = g.end_node(*route[k])
        if g.deg[nd] >= 3 and rng.random() < cfg.stop_prob:
            j = int(round((s_turn - 4.0) / ds))
            if 0 < j < K - 1:
                stops.append(j)
    v0 = 0.0 if rng.random() < 0.3 else float(rng.uniform(0.5, 1.0) * cfg.max_speed_mps)
    stops_a = np.asarray(sorted(set(stops)), np.int64)
    v = _speed_profile(kappa, v_cruise, stops_a, v0, cfg, ds)
    # clock: constant acceleration per knot interval, dwell segments at the stops
    v_a, v_b = v[:-1], v[1:]
    acc = (v_b**2 - v_a**2) / (2 * ds)
    dur = 2 * ds / np.maximum(v_a + v_b, 1e-3)
    dwell_len = rng.uniform(cfg.stop_s[0], cfg.stop_s[1], len(stops_a))
    seg_t, seg_s, seg_v, seg_a = [], [], [], []
    t, s_end = 0.0, 0.0
    stop_set = {int(j): float(d) for j, d in zip(stops_a, dwell_len, strict=True)}
    stop_times = []
    for i in range(K - 1):
        if i in stop_set:
            seg_t.append(t)
            seg_s.append(i * ds)
            seg_v.append(0.0)
            seg_a.append(0.0)
            stop_times.append((t, t + stop_set[i]))
            t += stop_set[i]
        seg_t.append(t)
        seg_s.append(i * ds)
        seg_v.append(float(v_a[i]))
        seg_a.append(float(acc[i]))
        t += float(dur[i])
        s_end = (i + 1) * ds
        if t > need_s + 5.0:
            break
    seg_t.append(t)  # sentinel: the end of the clock
    seg_s.append(s_end)
    seg_v.append(0.0)
    seg_a.append(0.0)
    if t < need_s:
        return None
    att = _attitude(town, xy, yaw, ds)
    knots = np.concatenate([xy, att, yaw[:, None]], 1)  # x, y, z, roll, pitch, yaw
    slopes = np.gradient(knots, ds, axis=0)
    clock = tuple(np.asarray(a, np.float64) for a in (seg_t, seg_s, seg_v, seg_a))
    return knots, slopes, clock, np.asarray(stop_times).reshape(-1, 2), turn_at * scale


def generate_drives(town: Town, n_drives: int, cfg: DriveConfig | None = None) -> list[Drive]:
    """`n_drives` drives of `cfg.n_frames` frames at `cfg.rate_hz` through `town`.

    Deterministic from (town style and seed, cfg.seed, drive index).
    """
    cfg = cfg or DriveConfig()
    g = _Graph(town)
    style_id = TOWN_STYLES.index(town.config.style) if town.config.style in TOWN_STYLES else 9
    edges_ok = np.flatnonzero(g.ok)
    drives: list[Drive] = []
    first_edges: list[int] = []
    for i in range(n_drives):
        rng = np.random.default_rng([int(town.config.seed), style_id, int(cfg.seed), i, 4242])
        t_lead = 0.2  # s of trajectory before the first frame
        duration = (cfg.n_frames - 1) / cfg.rate_hz
        need = t_lead + duration + 0.3
        if i == 0 or not first_edges:
            e = int(edges_ok[rng.integers(len(edges_ok))])
        else:
            e = int(first_edges[rng.integers(len(first_edges))])
        route = g.walk(rng, need * cfg.max_speed_mps + 300.0, (e, bool(rng.random() < 0.5)))
        built = None
        for _ in range(50):
            built = _build(town, g, route, cfg, np.random.default_rng(rng.integers(2**63)), need)
            if built is not None:
                break
            total = sum(g.arcs[e_][-1] for e_, _ in route)
            route = g.extend(rng, route, total, total * 1.5 + 200.0)
        if built is None:  # pragma: no cover - a network too small for the request
            raise RuntimeError("could not build a long enough drive")
        knots, slopes, (seg_t, seg_s, seg_v, seg_a), stop_times, turns = built
        t0 = float(rng.uniform(1.0, 60.0))
        path = DrivePath(PATH_DS_M, knots, slopes, seg_t, seg_s, seg_v, seg_a, t0 - t_lead)
        jitter = rng.uniform(-0.4e-3, 0.4e-3, cfg.n_frames)
        ts = t0 + np.arange(cfg.n_frames) / cfg.rate_hz + jitter
        ts[0] = max(ts[0], 0.0)
        T = path.poses(ts)
        _, v = path.s_v(ts)
        # keep only the route edges actually reached within the recording
        s_end, _ = path.s_v(np.array([ts[-1]]))
        n_used = int(np.searchsorted(turns, s_end[0])) + 1
        used = [int(e_) for e_, _ in route[:n_used]]
        if i == 0:
            first_edges = used
        drives.append(
            Drive(
                name=f"drive_{i + 1:04d}",
                timestamps_s=ts,
                T_imu2enu=T,
                speed_mps=np.maximum(v, 0.0),
                path=path,
                route_edges=used,
                stops_s=stop_times + path.t_offset if len(stop_times) else np.zeros((0, 2)),
            )
        )
    return drives

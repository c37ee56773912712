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
from dataclasses import dataclass

import numpy as np

from sibcl_fg.synth.geom2d import arc_lengths
from sibcl_fg.synth.routes import RouteGraph, lane_path
from sibcl_fg.synth.trajectory import Drive, DrivePath, gauss_smooth
from sibcl_fg.synth.world import TOWN_STYLES, Town

__all__ = ["Drive", "DriveConfig", "DrivePath", "generate_drives"]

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
    sm = gauss_smooth(np.stack([z0, gx, gy], -1), SUSPENSION_SIGMA_M / ds)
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


def _build(
    town: Town,
    g: RouteGraph,
    route: list[tuple[int, bool]],
    cfg: DriveConfig,
    rng: np.random.Generator,
    need_s: float,
) -> tuple | None:
    """Path knots, clock segments and stop times for a route (None if too short)."""
    raw, turn_at = lane_path(g, route, cfg.lane_offset_m)
    ds = PATH_DS_M
    xy = _resample_ds(raw, ds)
    raw_len = float(arc_lengths(raw)[-1])
    xy = gauss_smooth(xy, PATH_SMOOTH_SIGMA_M / ds)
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
    g = RouteGraph(town)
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

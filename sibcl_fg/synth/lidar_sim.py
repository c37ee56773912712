"""LiDAR simulator: an HDL-64E-like spinning scanner through the shared `SceneCaster`.

The sensor spins clockwise seen from above. A sweep of `sweep_s` is centred on `t_mid`: it
starts looking backwards (azimuth +180 deg), looks forward (azimuth 0) at `t_mid` and ends at
-180 deg, so each point's time fraction is the KITTI / KISS-ICP per-point timestamp
`0.5 * (-atan2(y, x) / pi + 1)` of its velodyne-frame coordinates. Each column of rays is cast
from the sensor pose at its own time, and its points are written in the velodyne frame of that
time: the scan is raw and motion-distorted, like KITTI's `.bin` files. Deskewing = mapping each
point with the pose at its own time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sibcl_fg.synth.materials import reflectance
from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.world import Cars, Town


@dataclass
class LidarConfig:
    n_beams: int = 64
    elev_max_deg: float = 2.0  # deg, top beam
    elev_min_deg: float = -24.9  # deg, bottom beam
    az_step_deg: float = 0.17  # deg, azimuth step between columns
    max_range_m: float = 120.0  # m
    min_range_m: float = 2.5  # m
    range_noise_m: float = 0.02  # m, 1-sigma
    dropout: float = 0.05  # base probability of a lost return (more on dark / far surfaces)
    sweep_s: float = 0.1  # s, duration of one revolution
    dynamic_slices: int = 10  # moving cars are re-posed this many times during the sweep
    upper_fraction: float = 0.385  # share of the elevation span of the upper (denser) half


@dataclass
class Scan:
    points: np.ndarray  # (N, 4) float32: x, y, z (m, velodyne frame at capture time), reflectance
    time_frac: np.ndarray  # (N,) float64 in [0, 1]: 0.5 * (-atan2(y, x) / pi + 1)
    t_start: float  # s, time of time_frac = 0
    t_end: float  # s, time of time_frac = 1
    ring: np.ndarray  # (N,) int16, beam index (0 = top beam)

    @property
    def times(self) -> np.ndarray:
        """(N,) s, capture time of each point."""
        return self.t_start + self.time_frac * (self.t_end - self.t_start)


def beam_elevations_deg(cfg: LidarConfig) -> np.ndarray:
    """(n_beams,) deg, top to bottom: two blocks like the HDL-64E, the upper one (half the
    beams over `upper_fraction` of the span, from +2 to about -8.3 deg) twice as dense."""
    n = cfg.n_beams
    if n == 1:
        return np.array([cfg.elev_max_deg], float)
    n_up = n // 2
    span = cfg.elev_max_deg - cfg.elev_min_deg
    split = cfg.elev_max_deg - cfg.upper_fraction * span
    up = np.linspace(cfg.elev_max_deg, split, n_up)
    step_low = (split - cfg.elev_min_deg) / max(n - n_up, 1)
    low = np.linspace(split - step_low, cfg.elev_min_deg, n - n_up)
    return np.concatenate([up, low])


def simulate_scan(
    caster: SceneCaster,
    town: Town,
    pose_velo_at: Callable[[np.ndarray], np.ndarray],
    t_mid: float,
    cfg: LidarConfig | None = None,
    rng: np.random.Generator | None = None,
    dynamic_at: Callable[[float], Cars | None] | None = None,
) -> Scan:
    """One motion-distorted sweep centred on `t_mid` (s).

    `pose_velo_at(times (M,))` gives `T_velo2enu` (M, 4, 4) at those times; `dynamic_at(t)` the
    moving cars at time t (re-posed `cfg.dynamic_slices` times a sweep). Misses (sky) and
    returns outside [min_range_m, max_range_m] are dropped, and points are dropped at random
    (base `dropout`, more on dark, far and grazing surfaces). Points are ordered by capture time,
    then by ring.
    """
    del town  # the caster holds the town
    cfg = cfg or LidarConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    n_az = int(round(360.0 / cfg.az_step_deg))
    frac_col = (np.arange(n_az) + 0.5) / n_az  # time fraction of each column
    az = np.pi - 2 * np.pi * frac_col  # clockwise from +180 deg
    times = t_mid + (frac_col - 0.5) * cfg.sweep_s
    el = np.deg2rad(beam_elevations_deg(cfg))
    nb = len(el)
    # unit directions in the velodyne frame, (n_az, nb, 3)
    d_velo = np.stack(
        [
            np.cos(el)[None, :] * np.cos(az)[:, None],
            np.cos(el)[None, :] * np.sin(az)[:, None],
            np.broadcast_to(np.sin(el)[None, :], (n_az, nb)),
        ],
        -1,
    )
    T = np.asarray(pose_velo_at(times), np.float64).reshape(n_az, 4, 4)
    d_enu = np.einsum("aij,abj->abi", T[:, :3, :3], d_velo)
    o_enu = np.broadcast_to(T[:, None, :3, 3], (n_az, nb, 3))
    d_enu = d_enu.reshape(-1, 3)
    o_enu = o_enu.reshape(-1, 3)
    n = n_az * nb
    # cast: one call per time slice of the moving cars (one call when there are none)
    n_sl = max(1, int(cfg.dynamic_slices)) if dynamic_at is not None else 1
    bounds = np.linspace(0, n_az, n_sl + 1).round().astype(int)
    t_hit = np.empty(n, np.float32)
    refl = np.empty(n, np.float32)
    cos_inc = np.empty(n, np.float32)
    for k in range(n_sl):
        a0, a1 = bounds[k], bounds[k + 1]
        if a1 <= a0:
            continue
        sl = slice(a0 * nb, a1 * nb)
        dyn = dynamic_at(float(times[(a0 + a1 - 1) // 2])) if dynamic_at is not None else None
        hits = caster.cast(o_enu[sl], d_enu[sl], max_range=cfg.max_range_m, dynamic=dyn)
        t_hit[sl] = hits.t
        refl[sl] = reflectance(hits)
        cos_inc[sl] = np.abs(np.einsum("ij,ij->i", hits.normal, d_enu[sl]))
    # noise and dropouts (fixed draw order: deterministic for a given rng state)
    noise = rng.standard_normal(n).astype(np.float32) * np.float32(cfg.range_noise_m)
    u_drop = rng.random(n, dtype=np.float32)
    u_refl = rng.standard_normal(n).astype(np.float32)
    r = t_hit + noise
    far = np.clip(t_hit / cfg.max_range_m, 0, 1)
    p_drop = cfg.dropout + 0.5 * far**2 * (1 - refl) ** 2 + 0.25 * np.clip(1 - 10 * cos_inc, 0, 1)
    keep = np.isfinite(t_hit) & (r >= cfg.min_range_m) & (r <= cfg.max_range_m) & (u_drop >= p_drop)
    idx = np.flatnonzero(keep)
    # reflectance as measured: material x incidence, plus a little noise
    meas = refl[idx] * (0.6 + 0.4 * cos_inc[idx]) + 0.02 * u_refl[idx]
    xyz = d_velo.reshape(-1, 3)[idx] * r[idx, None].astype(np.float64)
    points = np.concatenate([xyz, np.clip(meas, 0, 1)[:, None]], 1).astype(np.float32)
    p = points[:, :2].astype(np.float64)
    time_frac = np.clip(0.5 * (-np.arctan2(p[:, 1], p[:, 0]) / np.pi + 1), 0.0, 1.0)
    ring = (idx % nb).astype(np.int16)
    return Scan(
        points=points,
        time_frac=time_frac,
        t_start=float(t_mid - cfg.sweep_s / 2),
        t_end=float(t_mid + cfg.sweep_s / 2),
        ring=ring,
    )

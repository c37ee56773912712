"""Street layouts of the three town styles, as dense polylines before planarisation.

``downtown``: a slightly rotated grid of 60-110 m blocks with one or two curved avenues;
``suburb``: a perturbed grid with crescents (half-ellipse loops) and cul-de-sacs; ``rural``: a
few long roads with filleted bends, one crossing and one or two connecting lanes (so that
drives have loops).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sibcl_fg.synth.geom2d import bezier2, clip_run, fillet, resample, rot2
from sibcl_fg.synth.styles import Style, TownContext


@dataclass
class Street:
    """One street before planarisation."""

    poly: np.ndarray  # (M, 2) m, 1 m sampling
    width: float  # m
    main: bool = False  # through street / avenue
    bulb: bool = False  # cul-de-sac: turning circle at the end


def _positions(
    rng: np.random.Generator, cover: float, gap: tuple[float, float], w: float
) -> np.ndarray:
    """Positions of parallel streets across ``[-cover, cover]``, ``gap`` + ``w`` apart."""
    p = -cover + rng.uniform(10.0, 35.0)
    out = []
    while p <= cover - 10.0:
        out.append(p)
        p += rng.uniform(*gap) + w
    return np.asarray(out)


def _bump(line_t: np.ndarray, t0: float, length: float, amp: float) -> np.ndarray:
    """Lateral offset of a curved avenue: one smooth bulge (zero slope at both ends)."""
    u = np.clip((line_t - t0) / length, 0.0, 1.0)
    return amp * 0.5 * (1.0 - np.cos(2 * np.pi * u))


def _downtown_streets(
    rng: np.random.Generator, half: float, ext: float, st: Style
) -> tuple[list[Street], float]:
    alpha = math.radians(rng.uniform(5.0, 18.0)) * rng.choice([-1.0, 1.0])
    R = rot2(alpha)
    cover = half * (abs(math.cos(alpha)) + abs(math.sin(alpha)))
    span = ext * 1.5
    t = np.arange(-span, span + 0.5, 1.0)
    streets: list[Street] = []
    fam_pos = [_positions(rng, cover, (60.0, 110.0), st.street_w) for _ in range(2)]
    bumps: list[tuple[int, int, float, float, float]] = []  # family, line, t0, length, amp
    # the curved avenue: the column nearest the centre bulges into its wider neighbouring block
    for fam in (0, 1):
        pos = fam_pos[fam]
        if len(pos) == 0 or (fam == 1 and half < 190):
            continue
        k = int(np.argmin(np.abs(pos)))
        gaps = (
            pos[k] - pos[k - 1] if k > 0 else 200.0,
            pos[k + 1] - pos[k] if k + 1 < len(pos) else 200.0,
        )
        side = -1.0 if gaps[0] > gaps[1] else 1.0
        amp = float(np.clip(max(gaps) - 45.0, 25.0, 40.0))
        length = min(170.0, 1.3 * half)
        if fam == 0:
            tc = rng.uniform(-0.2, 0.2) * half
        else:  # keep the second bulge away from the first avenue
            k0, a0 = (bumps[0][1], abs(bumps[0][4])) if bumps else (0, 0.0)
            u0 = fam_pos[0][k0] if bumps else 0.0
            sgn = rng.choice([-1.0, 1.0])
            tc = u0 + sgn * (length / 2 + a0 + 30.0)
            if abs(tc) + length / 2 > 0.8 * half:
                tc = u0 - sgn * (length / 2 + a0 + 30.0)
            if abs(tc) + length / 2 > 0.8 * half:
                continue
        bumps.append((fam, k, tc - length / 2, length, side * amp))
    for fam in (0, 1):
        pos = fam_pos[fam]
        through = set(np.argsort(np.abs(pos))[:2].tolist()) if len(pos) > 2 else set()
        for k, p in enumerate(pos):
            d = np.zeros_like(t)
            main = k in through
            for bf, bk, t0, ln, amp in bumps:
                if bf == fam and bk == k:
                    d = _bump(t, t0, ln, amp)
                    main = True
            uv = np.stack([p + d, t], -1) if fam == 0 else np.stack([t, p + d], -1)
            poly = clip_run(uv @ R.T, ext if main else half + 20.0)
            if poly is not None and len(poly) > 20:
                streets.append(Street(resample(poly), st.main_w if main else st.street_w, main))
    return streets, alpha


def _suburb_streets(
    rng: np.random.Generator, half: float, ext: float, st: Style
) -> tuple[list[Street], float]:
    alpha = math.radians(rng.uniform(-8.0, 8.0))
    R = rot2(alpha)
    cover = half * (abs(math.cos(alpha)) + abs(math.sin(alpha)))
    span = ext * 1.5
    t = np.arange(-span, span + 0.5, 1.0)
    perturb = 7.0
    streets: list[Street] = []
    fam_pos = [_positions(rng, cover, (95.0, 135.0), st.street_w) for _ in range(2)]
    fam_d: list[list[np.ndarray]] = [[], []]
    for fam in (0, 1):
        pos = fam_pos[fam]
        through = set(np.argsort(np.abs(pos))[:1].tolist())
        for k, p in enumerate(pos):
            d = np.zeros_like(t)
            for _ in range(2):
                lam = rng.uniform(120.0, 300.0)
                d += (
                    rng.uniform(0.4, 1.0)
                    * perturb
                    * np.sin(2 * np.pi * t / lam + rng.uniform(0, 6.3))
                )
            fam_d[fam].append(d)
            main = k in through
            uv = np.stack([p + d, t], -1) if fam == 0 else np.stack([t, p + d], -1)
            poly = clip_run(uv @ R.T, ext if main else half + 20.0)
            if poly is not None and len(poly) > 20:
                streets.append(Street(resample(poly), st.main_w if main else st.street_w, main))
    # crescents and cul-de-sacs inside the blocks between rows k, k+1 and columns c, c+1
    cols, rows = fam_pos
    w = st.street_w
    blocks = []
    for k in range(len(rows) - 1):
        for c in range(len(cols) - 1):
            u_lo, u_hi = cols[c] + 2 * perturb + 18.0, cols[c + 1] - 2 * perturb - 18.0
            depth_max = rows[k + 1] - rows[k] - 2 * perturb - w - 30.0
            centre = R @ np.array([(cols[c] + cols[c + 1]) / 2, (rows[k] + rows[k + 1]) / 2])
            if u_hi - u_lo < 35.0 or depth_max < 28.0:
                continue
            blocks.append((float(np.abs(centre).max()), k, u_lo, u_hi, depth_max))
    inner = [b for b in blocks if b[0] <= half - 25.0]
    if not inner and blocks:  # tiny towns: at least the most central block gets a crescent
        inner = [min(blocks)]
    for i, (_, k, u_lo, u_hi, depth_max) in enumerate(inner):
        roll = rng.random()
        if i == 0 or roll < 0.4:  # crescent: a half ellipse from row k into the block and back
            chord = min(u_hi - u_lo, rng.uniform(45.0, 70.0))
            uc = rng.uniform(u_lo + chord / 2, max(u_lo + chord / 2, u_hi - chord / 2))
            depth = min(depth_max, rng.uniform(28.0, 45.0))
            dlt = math.asin(min(0.9, 4.0 / depth))
            phi = np.linspace(-dlt, np.pi + dlt, 600)
            u = uc + chord / 2 * np.cos(phi)
            v = rows[k] + np.interp(u, t, fam_d[1][k]) + depth * np.sin(phi)
            poly = np.stack([u, v], -1) @ R.T
            streets.append(Street(resample(poly), w - 0.5))
        elif i == 1 or roll < 0.7:  # cul-de-sac from row k+1 (going down into the block)
            uc = rng.uniform(u_lo + 10.0, u_hi - 10.0)
            ln = min(depth_max - 5.0, rng.uniform(35.0, 55.0))
            v_top = rows[k + 1] + np.interp(uc, t, fam_d[1][k + 1]) + 4.0
            v = np.linspace(v_top, v_top - 4.0 - ln, 200)
            u = uc + 3.0 * np.sin(np.linspace(0, rng.uniform(1.0, 2.5), 200))
            poly = np.stack([u, v], -1) @ R.T
            streets.append(Street(resample(poly), w - 0.5, bulb=True))
    return streets, alpha


def _rural_streets(
    rng: np.random.Generator, half: float, ext: float, st: Style
) -> tuple[list[Street], float]:
    S = 2 * half
    beta = math.radians(rng.uniform(-15.0, 15.0))
    R = rot2(beta)
    sig = rng.choice([-1.0, 1.0])
    # road A, west to east, with a dog-leg in the core
    y1 = rng.uniform(-0.08, 0.08) * S
    w1 = np.array([-0.25 * S, y1])
    h1 = sig * math.radians(rng.uniform(35.0, 50.0))
    w2 = w1 + rng.uniform(0.15, 0.22) * S * np.array([math.cos(h1), math.sin(h1)])
    wa = np.array(
        [
            [-ext * 1.3, y1 + rng.uniform(-0.05, 0.05) * S],
            [-0.45 * S, y1 + rng.uniform(-0.02, 0.02) * S],
            w1,
            w2,
            [w2[0] + 0.3 * S, w2[1] + rng.uniform(-0.03, 0.03) * S],
            [ext * 1.3, w2[1] + rng.uniform(-0.08, 0.08) * S],
        ]
    )
    road_a = fillet(wa, rng.uniform(40.0, 65.0))
    # road B, south to north, crossing A on its straight eastern part
    xb = w2[0] + rng.uniform(0.08, 0.16) * S
    wb = np.array(
        [
            [xb + rng.uniform(-0.06, 0.06) * S, -ext * 1.3],
            [xb + rng.uniform(-0.03, 0.03) * S, -0.3 * S],
            [xb, w2[1]],
            [xb + rng.uniform(-0.03, 0.03) * S, w2[1] + 0.3 * S],
            [xb + rng.uniform(-0.06, 0.06) * S, ext * 1.3],
        ]
    )
    road_b = fillet(wb, rng.uniform(60.0, 120.0))

    def y_on(poly: np.ndarray, x: float) -> float:
        i = int(np.argmin(np.abs(poly[:, 0] - x)))
        return float(poly[i, 1])

    def x_on(poly: np.ndarray, y: float) -> float:
        i = int(np.argmin(np.abs(poly[:, 1] - y)))
        return float(poly[i, 0])

    def connector(xa: float, yb: float) -> np.ndarray:
        pa = np.array([xa, y_on(road_a, xa)])
        pb = np.array([x_on(road_b, yb), yb])
        ctrl = np.array([xa, yb])
        c = bezier2(pa, ctrl, pb)
        t0 = (c[0] - c[1]) / np.linalg.norm(c[0] - c[1])
        t1 = (c[-1] - c[-2]) / np.linalg.norm(c[-1] - c[-2])
        return np.concatenate([[c[0] + 5.0 * t0], c, [c[-1] + 5.0 * t1]])

    streets = [
        Street(resample(clip_run(road_a @ R.T, ext)), st.main_w, True),
        Street(resample(clip_run(road_b @ R.T, ext)), st.street_w, True),
    ]
    lanes = [connector(-rng.uniform(0.28, 0.34) * S, -sig * rng.uniform(0.25, 0.32) * S)]
    if rng.random() < 1.0:  # a second loop on the other side of the crossing
        lanes.append(
            connector(rng.uniform(0.28, 0.34) * S, w2[1] + sig * rng.uniform(0.1, 0.15) * S)
        )
    for c in lanes:
        streets.append(Street(resample(c @ R.T), 6.5))
    return streets, beta


def street_layout(ctx: TownContext) -> tuple[list[Street], float]:
    """The streets of the town's style and the angle (rad) of its grid."""
    if ctx.cfg.style == "downtown":
        return _downtown_streets(ctx.rng, ctx.half, ctx.ext, ctx.style)
    if ctx.cfg.style == "suburb":
        return _suburb_streets(ctx.rng, ctx.half, ctx.ext, ctx.style)
    return _rural_streets(ctx.rng, ctx.half, ctx.ext, ctx.style)

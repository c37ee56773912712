"""Materials of the synthetic world: albedo for the camera and the satellite, LiDAR reflectance.

Every texture is a function of world position (or of the surface coordinates `Hits.uvw`, which
are fixed on the object) and of object ids, never of the view: the car's camera and the
satellite see the same lane markings, crosswalks, curbs, sidewalk slabs, parking stripes, grass
patches and roof details. What differs between the two views is the `Appearance` (colours,
season of the vegetation, colour grading); exposure, blur and compression are the renderers'.

Colours are linear RGB in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from sibcl_fg.synth.scene import PARTS, Hits
from sibcl_fg.synth.world import CLASSES, Town


def _rgb(*v: float) -> np.ndarray:
    return np.array(v, np.float32)


@dataclass
class Appearance:
    """How surfaces look: base colours per class, texture contrasts, palettes, grading."""

    ground: dict[str, np.ndarray] = field(
        default_factory=lambda: {
            "road": _rgb(0.085, 0.085, 0.09),
            "marking": _rgb(0.75, 0.75, 0.72),
            "crosswalk": _rgb(0.78, 0.78, 0.75),
            "sidewalk": _rgb(0.36, 0.35, 0.33),
            "curb": _rgb(0.45, 0.44, 0.42),
            "grass": _rgb(0.10, 0.20, 0.05),
            "parking": _rgb(0.11, 0.11, 0.115),
            "field": _rgb(0.30, 0.26, 0.12),
            "dirt": _rgb(0.28, 0.21, 0.14),
        }
    )
    asphalt_contrast: float = 0.25  # relative brightness variation of 2-8 m asphalt patches
    asphalt_grain: float = 0.25  # relative brightness variation of the 5 cm grain
    marking_wear: float = 0.25  # fraction of a marking's brightness lost where worn
    slab_size_m: float = 1.5  # m, sidewalk slabs (world-aligned grid)
    grass_dry: np.ndarray = field(default_factory=lambda: _rgb(0.22, 0.21, 0.08))
    grass_lush: np.ndarray = field(default_factory=lambda: _rgb(0.06, 0.16, 0.03))
    grass_contrast: float = 0.6  # how strongly the grass patches vary
    parking_stripes: bool = True  # white bay lines in parking lots (world-aligned, 2.6 m)
    canopy: np.ndarray = field(default_factory=lambda: _rgb(0.07, 0.15, 0.04))  # season
    canopy_variation: float = 0.25  # per-tree relative colour variation
    canopy_contrast: float = 0.45  # leaf clumps
    trunk: np.ndarray = field(default_factory=lambda: _rgb(0.16, 0.11, 0.07))
    facade_palette: np.ndarray = field(
        default_factory=lambda: np.array(
            [
                [0.55, 0.50, 0.42],
                [0.45, 0.30, 0.22],
                [0.62, 0.62, 0.60],
                [0.40, 0.42, 0.45],
                [0.60, 0.52, 0.35],
                [0.35, 0.33, 0.30],
            ],
            np.float32,
        )  # fmt: skip
    )
    window: np.ndarray = field(default_factory=lambda: _rgb(0.05, 0.07, 0.09))
    window_sky: np.ndarray = field(default_factory=lambda: _rgb(0.35, 0.45, 0.55))  # reflection
    door: np.ndarray = field(default_factory=lambda: _rgb(0.12, 0.08, 0.05))
    roof_palette: np.ndarray = field(
        default_factory=lambda: np.array(
            [[0.30, 0.30, 0.29], [0.42, 0.16, 0.10], [0.14, 0.15, 0.17], [0.50, 0.49, 0.46]],
            np.float32,
        )  # per roof_style % 4: gravel, tiles, membrane, concrete
    )
    roof_detail: np.ndarray = field(default_factory=lambda: _rgb(0.62, 0.62, 0.60))  # AC units
    pole: np.ndarray = field(default_factory=lambda: _rgb(0.35, 0.36, 0.37))
    sign_palette: np.ndarray = field(
        default_factory=lambda: np.array(
            [[0.80, 0.80, 0.78], [0.05, 0.15, 0.55], [0.65, 0.05, 0.05], [0.80, 0.60, 0.05]],
            np.float32,
        )
    )
    car_glass: np.ndarray = field(default_factory=lambda: _rgb(0.04, 0.05, 0.06))
    car_wheel: np.ndarray = field(default_factory=lambda: _rgb(0.03, 0.03, 0.03))
    car_saturation: float = 1.0  # scales the saturation of Cars.colour
    car_gain: float = 0.8  # Cars.colour is display RGB; this maps it to an albedo
    saturation: float = 1.0  # global colour grading: saturation ...
    gain: np.ndarray = field(default_factory=lambda: _rgb(1.0, 1.0, 1.0))  # ... and RGB gain
    seed: int = 0  # texture noise seed (shared by both presets: same world, same textures)


CAMERA_APPEARANCE = Appearance()

# The satellite saw the town in another season (autumn trees, drier grass), from another
# camera (warmer, less saturated grading).
SATELLITE_APPEARANCE = replace(
    Appearance(),
    canopy=_rgb(0.20, 0.13, 0.04),
    canopy_variation=0.4,
    grass_dry=_rgb(0.27, 0.24, 0.11),
    grass_lush=_rgb(0.11, 0.17, 0.05),
    grass_contrast=0.8,
    roof_palette=np.array(
        [[0.34, 0.33, 0.31], [0.46, 0.20, 0.13], [0.18, 0.18, 0.19], [0.55, 0.53, 0.49]],
        np.float32,
    ),
    car_saturation=0.8,
    saturation=0.8,
    gain=_rgb(1.06, 1.0, 0.9),
)


# --------------------------------------------------------------------------------------------
# Hash noise (vectorised, deterministic).
# --------------------------------------------------------------------------------------------
def hash_u32(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """A well-mixed uint32 hash of integer arrays (broadcast)."""
    h = np.uint32((seed * 0x9E3779B1 + 0x7F4A7C15) & 0xFFFFFFFF)
    mults = (0x8DA6B343, 0xD8163841, 0xCB1AB31F, 0x165667B1)
    for k, a in enumerate(ints):
        a = np.asarray(a).astype(np.int64).astype(np.uint32)
        h = h ^ (a * np.uint32(mults[k % 4]))
        h = (h << np.uint32(13)) | (h >> np.uint32(19))
    h = np.asarray(h, np.uint32)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return h


def hash01(*ints: np.ndarray, seed: int = 0) -> np.ndarray:
    """Hash of integer arrays to float32 in [0, 1)."""
    return (hash_u32(*ints, seed=seed) >> np.uint32(8)).astype(np.float32) * np.float32(2**-24)


def value_noise(x: np.ndarray, y: np.ndarray, cell: float, seed: int = 0) -> np.ndarray:
    """Smooth 2D value noise in [0, 1) with lattice spacing `cell` (m)."""
    gx = np.asarray(x, np.float64) / cell
    gy = np.asarray(y, np.float64) / cell
    ix, iy = np.floor(gx), np.floor(gy)
    fx = (gx - ix).astype(np.float32)
    fy = (gy - iy).astype(np.float32)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    a = hash01(ix, iy, seed=seed)
    b = hash01(ix + 1, iy, seed=seed)
    c = hash01(ix, iy + 1, seed=seed)
    d = hash01(ix + 1, iy + 1, seed=seed)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def fbm(x: np.ndarray, y: np.ndarray, cell: float, octaves: int = 3, seed: int = 0) -> np.ndarray:
    """Fractal value noise in [0, 1): octaves at cell, cell/2, ... with halving weights."""
    total = np.zeros(np.shape(x), np.float32)
    w, norm = 1.0, 0.0
    for k in range(octaves):
        total += np.float32(w) * value_noise(x, y, cell / 2**k, seed=seed + 101 * k)
        norm += w
        w *= 0.5
    return total / np.float32(norm)


# --------------------------------------------------------------------------------------------
# Facade layout (shared by albedo and reflectance).
# --------------------------------------------------------------------------------------------
_FLOOR_H = np.array([3.0, 3.3, 2.8, 3.6], np.float32)  # m, per facade_style % 4
_BAY_W = np.array([2.6, 3.2, 2.2, 4.0], np.float32)  # m
_WIN_FRAC = np.array([0.55, 0.7, 0.45, 0.8], np.float32)  # window width / bay width


def facade_layout(uvw: np.ndarray, style: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Window and door masks on walls from (s, h, L) and facade style; and a per-window id."""
    s, h, length = uvw[:, 0], uvw[:, 1], np.maximum(uvw[:, 2], 1e-3)
    k = np.asarray(style, np.int64) % 4
    fh, bw, wf = _FLOOR_H[k], _BAY_W[k], _WIN_FRAC[k]
    margin = np.float32(0.6)
    nb = np.maximum(1, np.floor((length - 2 * margin) / bw))
    bay_w = (length - 2 * margin) / nb
    sb = (s - margin) / np.maximum(bay_w, 1e-3)
    bay = np.floor(sb)
    fs = sb - bay
    floor = np.floor(h / fh)
    fz = h / fh - floor
    inside = (sb >= 0) & (bay < nb)
    half = wf / 2
    window = inside & (np.abs(fs - 0.5) < half) & (fz > 0.3) & (fz < 0.82)
    door = inside & (floor == 0) & (bay == np.floor(nb / 2)) & (np.abs(fs - 0.5) < 0.22) & (h < 2.2)
    window &= ~(floor == 0) | (~door & (fz > 0.35))
    win_id = (bay * 1000 + floor).astype(np.int64)
    return window, door, win_id


def _grade(rgb: np.ndarray, app: Appearance) -> np.ndarray:
    if app.saturation != 1.0:
        grey = rgb.mean(1, keepdims=True)
        rgb = grey + (rgb - grey) * np.float32(app.saturation)
    return np.clip(rgb * np.asarray(app.gain, np.float32), 0, 1)


# --------------------------------------------------------------------------------------------
# Albedo.
# --------------------------------------------------------------------------------------------
def _ground_albedo(cls: np.ndarray, x: np.ndarray, y: np.ndarray, app: Appearance) -> np.ndarray:
    out = np.zeros((len(cls), 3), np.float32)
    sd = app.seed
    table = np.zeros((256, 3), np.float32)
    for name, rgb in app.ground.items():
        table[CLASSES[name]] = rgb
    out[:] = table[cls]

    def sel(*names: str) -> np.ndarray:
        return np.flatnonzero(np.isin(cls, [CLASSES[n] for n in names]))

    # asphalt: large patches and a fine grain
    i = sel("road", "parking", "marking", "crosswalk")
    if len(i):
        xi, yi = x[i], y[i]
        patch = 1 + app.asphalt_contrast * (fbm(xi, yi, 6.0, 2, sd + 1) - 0.5) * 2
        grain = (
            1
            + app.asphalt_grain
            * (hash01(np.floor(xi / 0.05), np.floor(yi / 0.05), seed=sd + 2) - 0.5)
            * 2
        )
        tex = patch * grain
        m = np.isin(cls[i], [CLASSES["marking"], CLASSES["crosswalk"]])
        if m.any():  # paint has its own texture: it wears off in patches
            wear = np.clip((value_noise(xi[m], yi[m], 0.7, sd + 3) - 0.4) * 2, 0, 1)
            tex[m] = (1 - app.marking_wear * wear) * (0.95 + 0.1 * grain[m] - 0.1)
        out[i] *= tex[:, None]
        p = cls[i] == CLASSES["parking"]
        if app.parking_stripes and p.any():
            xp, yp = xi[p], yi[p]
            fx = np.mod(xp, 2.6)
            fy = np.mod(yp, 12.0)
            stripe = (fx < 0.12) & (((fy > 0.5) & (fy < 5.3)) | ((fy > 6.7) & (fy < 11.5)))
            stripe |= (np.abs(fy - 6.0) < 0.06) & (fx > 0.2)
            out[i[p][stripe]] = app.ground["marking"]
    # sidewalk: slabs with joints and per-slab tint
    i = sel("sidewalk")
    if len(i):
        g = app.slab_size_m
        u, v = x[i] / g, y[i] / g
        fu, fv = u - np.floor(u), v - np.floor(v)
        joint = (np.minimum(fu, 1 - fu) < 0.025 / g) | (np.minimum(fv, 1 - fv) < 0.025 / g)
        tint = 0.9 + 0.2 * hash01(np.floor(u), np.floor(v), seed=sd + 4)
        grain = 0.92 + 0.16 * hash01(np.floor(x[i] / 0.04), np.floor(y[i] / 0.04), seed=sd + 5)
        out[i] *= (tint * grain * np.where(joint, 0.7, 1.0))[:, None]
    i = sel("curb")
    if len(i):
        out[i] *= (0.9 + 0.2 * value_noise(x[i], y[i], 0.5, sd + 6))[:, None]
    # grass: lush / dry patches, a fine grain
    i = sel("grass")
    if len(i):
        xi, yi = x[i], y[i]
        m = np.clip(0.5 + (fbm(xi, yi, 5.0, 3, sd + 7) - 0.5) * 2 * app.grass_contrast, 0, 1)
        dry = np.clip((value_noise(xi, yi, 11.0, sd + 8) - 0.55) * 4, 0, 1)[:, None]
        base = app.grass_lush * (1 - m[:, None]) + app.ground["grass"] * m[:, None]
        base = base * (1 - dry) + app.grass_dry * dry
        grain = 0.85 + 0.3 * hash01(np.floor(xi / 0.08), np.floor(yi / 0.08), seed=sd + 9)
        out[i] = base * grain[:, None]
    i = sel("field")
    if len(i):
        rows = 0.92 + 0.08 * np.cos(2 * np.pi * x[i] / 0.9)  # crop rows (world-aligned)
        out[i] *= (rows * (0.8 + 0.4 * fbm(x[i], y[i], 8.0, 2, sd + 10)))[:, None]
    i = sel("dirt")
    if len(i):
        out[i] *= (0.75 + 0.5 * fbm(x[i], y[i], 2.0, 3, sd + 11))[:, None]
    return out


def _wall_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Walls: facade colour per building with grain, windows (glass reflecting the sky) and
    doors."""
    sd = app.seed
    uvw, st, ob = hits.uvw[i], hits.style[i].astype(np.int64), hits.obj_id[i]
    pal = app.facade_palette
    base = pal[(st + 2 * ob) % len(pal)] * (0.85 + 0.3 * hash01(ob, seed=sd + 20))[:, None]
    grain = 0.9 + 0.2 * hash01(
        np.floor(uvw[:, 0] / 0.1), np.floor(uvw[:, 1] / 0.1), ob, seed=sd + 21
    )
    col = base * grain[:, None]
    window, door, wid = facade_layout(uvw, st)
    refl = hash01(wid, ob, seed=sd + 22)[:, None] * 0.6
    glass = app.window * (1 - refl) + app.window_sky * refl
    col = np.where(window[:, None], glass, col)
    return np.where(door[:, None], app.door, col)


def _roof_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Roofs: four textures by roof_style (gravel, tiles, membrane, concrete), AC units on
    all but the tiled ones."""
    sd = app.seed
    x, y = hits.xyz[i, 0], hits.xyz[i, 1]
    u, v = hits.uvw[i, 0], hits.uvw[i, 1]
    st, ob = hits.style[i].astype(np.int64) % 4, hits.obj_id[i]
    col = app.roof_palette[st] * (0.85 + 0.3 * hash01(ob, seed=sd + 30))[:, None]
    fine = hash01(np.floor(x / 0.06), np.floor(y / 0.06), seed=sd + 31)
    tex = np.ones(len(i), np.float32)
    tex = np.where(st == 0, 0.8 + 0.4 * fine, tex)  # gravel
    tiles = (np.mod(v, 0.5) < 0.06) | (np.mod(u + 0.15 * np.floor(v / 0.5), 0.3) < 0.04)
    tex = np.where(st == 1, np.where(tiles, 0.75, 0.9 + 0.2 * fine), tex)
    seams = np.mod(u, 1.0) < 0.05
    tex = np.where(st == 2, np.where(seams, 1.5, 0.95 + 0.1 * fine), tex)
    patches = fbm(x, y, 3.0, 2, sd + 32)
    tex = np.where(st == 3, 0.8 + 0.4 * patches, tex)
    col *= tex[:, None]
    cu, cv = np.floor(u / 3.5), np.floor(v / 3.5)
    fu, fv = u / 3.5 - cu, v / 3.5 - cv
    unit = (hash01(cu, cv, ob, seed=sd + 33) < 0.18) & (st != 1)
    unit &= (np.abs(fu - 0.5) < 0.22) & (np.abs(fv - 0.5) < 0.16)
    return np.where(unit[:, None], app.roof_detail, col)


def _trunk_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Trunks: bark blocks around and along the trunk."""
    bark = 0.75 + 0.5 * hash01(
        np.floor(hits.uvw[i, 0] * 5),
        np.floor(hits.uvw[i, 1] * 6),
        hits.obj_id[i],
        seed=app.seed + 40,
    )
    return app.trunk * bark[:, None]


def _canopy_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Canopies: the season's colour varied per tree, with leaf clumps."""
    sd = app.seed
    x, y = hits.xyz[i, 0], hits.xyz[i, 1]
    ob = hits.obj_id[i]
    z = hits.xyz[i, 2]
    var = 1 + app.canopy_variation * (hash01(ob, np.arange(3)[:, None], seed=sd + 50).T - 0.5) * 2
    clumps = 1 + app.canopy_contrast * (fbm(x + 0.8 * z, y - 0.6 * z, 1.2, 2, sd + 51) - 0.5) * 2
    return app.canopy * var * clumps[:, None]


def _pole_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Poles: bare metal."""
    return app.pole


def _sign_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Sign plates: a coloured face with a white rim at the front, metal at the back."""
    front = hits.uvw[i, 0] > 0
    face = app.sign_palette[hits.obj_id[i] % len(app.sign_palette)]
    rim = np.maximum(np.abs(hits.uvw[i, 1]), np.abs(hits.uvw[i, 2])) > 0.25
    face = np.where(rim[:, None], app.sign_palette[0], face)
    return np.where(front[:, None], face, app.pole)


def _car_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Car bodies and cabins: Cars.colour on the body and the cabin roof, glass on the cabin
    sides."""
    part = hits.part
    col = hits.colour[i] * np.float32(app.car_gain)
    if app.car_saturation != 1.0:
        grey = col.mean(1, keepdims=True)
        col = grey + (col - grey) * np.float32(app.car_saturation)
    glass = (part[i] == PARTS["car_cabin"]) & (np.abs(hits.normal[i, 2]) < 0.7)
    return np.where(glass[:, None], app.car_glass, col)


def _wheel_albedo(hits: Hits, i: np.ndarray, app: Appearance) -> np.ndarray:
    """Wheels: black."""
    return app.car_wheel


_ALBEDO_BY_PART = (
    (("wall",), _wall_albedo),
    (("roof",), _roof_albedo),
    (("trunk",), _trunk_albedo),
    (("canopy",), _canopy_albedo),
    (("pole",), _pole_albedo),
    (("sign",), _sign_albedo),
    (("car_body", "car_cabin"), _car_albedo),
    (("car_wheel",), _wheel_albedo),
)
"""The albedo of each object part (terrain has its own, by ground class)."""


def albedo(hits: Hits, town: Town, appearance: Appearance = CAMERA_APPEARANCE) -> np.ndarray:
    """(N, 3) float32 linear albedo of the hits (0 on misses), graded by `appearance`."""
    del town  # everything needed travels in the hits (kept in the signature for future textures)
    app = appearance
    out = np.zeros((len(hits), 3), np.float32)
    part = hits.part
    i = np.flatnonzero(part == PARTS["terrain"])
    if len(i):
        out[i] = _ground_albedo(hits.class_id[i], hits.xyz[i, 0], hits.xyz[i, 1], app)
    for names, part_albedo in _ALBEDO_BY_PART:
        i = np.flatnonzero(np.isin(part, [PARTS[n] for n in names]))
        if len(i):
            out[i] = part_albedo(hits, i, app)
    return _grade(np.clip(out, 0, 1), app)


# --------------------------------------------------------------------------------------------
# LiDAR reflectance.
# --------------------------------------------------------------------------------------------
_REFL = np.zeros(256, np.float32)
for _name, _r in {
    "road": 0.10, "marking": 0.75, "crosswalk": 0.75, "sidewalk": 0.25, "curb": 0.30,
    "grass": 0.35, "parking": 0.12, "field": 0.30, "dirt": 0.22, "building": 0.30,
    "tree": 0.40, "trunk": 0.25, "pole": 0.45, "sign": 0.95, "car": 0.22,
}.items():  # fmt: skip
    _REFL[CLASSES[_name]] = _r


def reflectance(hits: Hits) -> np.ndarray:
    """(N,) float32 LiDAR reflectance in [0, 1] by material (0 on misses).

    Lane markings, crosswalks and sign fronts (retro-reflective) are high, asphalt low,
    vegetation mid, glass (windows, car cabins) very low. A little deterministic variation
    keyed on the world position is added; the LiDAR adds its own noise.
    """
    r = _REFL[hits.class_id].copy()
    part = hits.part
    i = np.flatnonzero(part == PARTS["wall"])
    if len(i):
        window, door, _ = facade_layout(hits.uvw[i], hits.style[i])
        r[i[window]] = 0.05
        r[i[door]] = 0.2
    i = np.flatnonzero(part == PARTS["roof"])
    if len(i):
        r[i] = np.array([0.25, 0.2, 0.12, 0.35], np.float32)[hits.style[i].astype(np.int64) % 4]
    i = np.flatnonzero(part == PARTS["sign"])
    if len(i):
        r[i[hits.uvw[i, 0] <= 0]] = 0.45  # back of the plate: bare metal
    i = np.flatnonzero(part == PARTS["car_cabin"])
    if len(i):
        r[i[np.abs(hits.normal[i, 2]) < 0.7]] = 0.05
    r[part == PARTS["car_wheel"]] = 0.04
    h = np.flatnonzero(hits.hit)
    if len(h):
        p = hits.xyz[h]
        jit = hash01(
            np.floor(p[:, 0] / 0.2), np.floor(p[:, 1] / 0.2), np.floor(p[:, 2] / 0.2), seed=77
        )
        r[h] *= 0.9 + 0.2 * jit
    return np.clip(r, 0, 1).astype(np.float32)

"""Triangle meshes of a town for the ray caster, each triangle labelled.

- terrain: an indexed grid mesh through the `town.terrain` samples (cell centres), padded to
  the town extent with the border values (as `Terrain.height` clamps); each cell is split along
  the diagonal whose ends differ least in height, so curbs keep a clean step;
- buildings: prisms, walls from `base_z_m` to `base_z_m + height_m` and an ear-clipped flat roof;
- trees: a 10-sided trunk from below the ground into the canopy, and an ellipsoidal canopy (a
  scaled icosphere) centred at `ground + trunk_height + canopy_half_height`;
- poles: 8-sided cylinders with a top cap, and a 0.6 x 0.6 x 0.04 m sign plate whose face
  normal points along `sign_yaw`;
- cars: a body box, a smaller cabin box and four wheel boxes, standing on the terrain.

Every triangle carries a class id (`world.CLASSES`), an object index and a part id (`PARTS`).
Vertices carry 3 surface coordinates (see `scene.Hits.uvw`) that the procedural textures of
`materials.py` read, so that every view sees the same texture at the same world point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sibcl_fg.synth.world import CLASSES, Cars, Terrain, Town

# Part ids of `Hits.part`: what kind of surface of an object was hit.
PARTS: dict[str, int] = {
    "none": 0,
    "terrain": 1,
    "wall": 2,
    "roof": 3,
    "trunk": 4,
    "canopy": 5,
    "pole": 6,
    "sign": 7,
    "car_body": 8,
    "car_cabin": 9,
    "car_wheel": 10,
}

SIGN_SIZE_M = 0.6  # m, side of the square sign plates
SIGN_THICKNESS_M = 0.04  # m
TRUNK_SIDES = 10
POLE_SIDES = 8
CANOPY_SUBDIV = 2  # icosphere subdivisions (320 faces)
BURY_M = 0.3  # m, trunks and poles start this far below the ground


# --------------------------------------------------------------------------------------------
# Mesh building blocks (vectorised over objects).
# --------------------------------------------------------------------------------------------
@dataclass
class Mesh:
    """Triangles with per-face labels and per-vertex surface coordinates."""

    verts: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    cls: np.ndarray  # (F,) uint8
    obj: np.ndarray  # (F,) int32
    part: np.ndarray  # (F,) uint8
    style: np.ndarray  # (F,) int16
    attrs: np.ndarray  # (V, 3) float32

    @staticmethod
    def make(
        verts: ArrayLike,
        faces: ArrayLike,
        cls: ArrayLike,
        obj: ArrayLike,
        part: ArrayLike,
        attrs: ArrayLike,
        style: ArrayLike | None = None,
    ) -> Mesh:
        """A mesh; per-face labels (class, object, part, style) broadcast to the faces."""
        nf = len(faces)
        return Mesh(
            verts=np.asarray(verts, np.float64).reshape(-1, 3),
            faces=np.asarray(faces, np.int64).reshape(-1, 3),
            cls=np.broadcast_to(np.asarray(cls, np.uint8), (nf,)).copy(),
            obj=np.broadcast_to(np.asarray(obj, np.int32), (nf,)).copy(),
            part=np.broadcast_to(np.asarray(part, np.uint8), (nf,)).copy(),
            style=np.broadcast_to(
                np.asarray(-1 if style is None else style, np.int16), (nf,)
            ).copy(),
            attrs=np.asarray(attrs, np.float32).reshape(-1, 3),
        )

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        """One mesh of all (object indices kept, vertex indices offset)."""
        meshes = [m for m in meshes if len(m.faces)]
        if not meshes:
            return Mesh.make(np.zeros((0, 3)), np.zeros((0, 3)), 0, -1, 0, np.zeros((0, 3)))
        offsets = np.cumsum([0] + [len(m.verts) for m in meshes[:-1]])
        return Mesh(
            verts=np.concatenate([m.verts for m in meshes]),
            faces=np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
            cls=np.concatenate([m.cls for m in meshes]),
            obj=np.concatenate([m.obj for m in meshes]),
            part=np.concatenate([m.part for m in meshes]),
            style=np.concatenate([m.style for m in meshes]),
            attrs=np.concatenate([m.attrs for m in meshes]),
        )


def _icosphere(subdiv: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere (vertices (V, 3), faces (F, 3)), outward winding."""
    p = (1 + 5**0.5) / 2
    v = [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p],
         [0, 1, -p], [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    verts = [np.array(x, float) / np.linalg.norm(x) for x in v]
    faces = f
    for _ in range(subdiv):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int, cache: dict[tuple[int, int], int] = cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return np.array(verts), np.array(faces, np.int64)


def _cylinders(xy, z0, z1, radius, sides: int, cap: bool, cls, obj, part) -> Mesh:
    """Vertical cylinders (n objects) with side walls and an optional top cap.

    Vertex attrs: (angle, h above z0 + BURY_M (i.e. above the ground), 0); the seam is doubled so
    that the angle does not wrap inside a face.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return Mesh.concat([])
    ang = np.linspace(0, 2 * np.pi, sides + 1)  # (S+1,), seam doubled
    ca, sa = np.cos(ang), np.sin(ang)
    r = np.asarray(radius, float)[:, None]
    x = xy[:, 0:1] + r * ca
    y = xy[:, 1:2] + r * sa
    zb = np.broadcast_to(np.asarray(z0, float)[:, None], x.shape)
    zt = np.broadcast_to(np.asarray(z1, float)[:, None], x.shape)
    ring_b = np.stack([x, y, zb], -1)  # (n, S+1, 3)
    ring_t = np.stack([x, y, zt], -1)
    hb = np.full(x.shape, -BURY_M)
    ht = zt - zb - BURY_M
    angs = np.broadcast_to(ang, x.shape)
    att_b = np.stack([angs, hb, np.zeros_like(hb)], -1)
    att_t = np.stack([angs, ht, np.zeros_like(ht)], -1)
    nv = 2 * (sides + 1) + (sides + 2 if cap else 0)
    parts_v = [ring_b, ring_t]
    parts_a = [att_b, att_t]
    k = np.arange(sides)
    b0, b1, t0, t1 = k, k + 1, sides + 1 + k, sides + 2 + k
    tri = [np.stack([b0, b1, t1], -1), np.stack([b0, t1, t0], -1)]
    if cap:
        centre = np.stack([xy[:, 0], xy[:, 1], zt[:, 0]], -1)[:, None]
        parts_v += [ring_t, centre]
        parts_a += [att_t, np.stack([np.zeros(n), ht[:, 0], np.zeros(n)], -1)[:, None]]
        c0 = 2 * (sides + 1)
        tri.append(np.stack([c0 + k, c0 + k + 1, np.full(sides, c0 + sides + 1)], -1))
    verts = np.concatenate(parts_v, 1).reshape(-1, 3)
    attrs = np.concatenate(parts_a, 1).reshape(-1, 3)
    tri = np.concatenate(tri)
    faces = (tri[None] + nv * np.arange(n)[:, None, None]).reshape(-1, 3)
    per = len(tri)
    obj = np.repeat(np.asarray(obj, np.int32).reshape(-1), per)
    return Mesh.make(verts, faces, cls, obj, part, attrs)


_BOX_CORNERS = np.array(
    [
        [-1, -1, 0],
        [1, -1, 0],
        [1, 1, 0],
        [-1, 1, 0],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, 1],
        [-1, 1, 1],
    ],
    float,
)
_BOX_FACES = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
    np.int64,
)  # fmt: skip


def _boxes(cxy, yaw, base_z, offset, half_lw, z0, z1, cls, obj, part) -> Mesh:
    """Oriented boxes (n): centre `cxy + R(yaw) offset`, half sizes `half_lw`, z in [z0, z1] above
    `base_z`. Vertex attrs: (along, across, h) in the box owner's frame (origin at cxy, base_z).
    """
    cxy = np.asarray(cxy, float).reshape(-1, 2)
    n = len(cxy)
    if n == 0:
        return Mesh.concat([])
    yaw = np.asarray(yaw, float).reshape(n)
    off = np.broadcast_to(np.asarray(offset, float), (n, 2))
    hlw = np.broadcast_to(np.asarray(half_lw, float), (n, 2))
    z0 = np.broadcast_to(np.asarray(z0, float), (n,))
    z1 = np.broadcast_to(np.asarray(z1, float), (n,))
    loc_xy = off[:, None, :] + hlw[:, None, :] * _BOX_CORNERS[None, :, :2]  # (n, 8, 2)
    loc_z = z0[:, None] + (z1 - z0)[:, None] * _BOX_CORNERS[None, :, 2]  # (n, 8)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    wx = cxy[:, 0:1] + c * loc_xy[..., 0] - s * loc_xy[..., 1]
    wy = cxy[:, 1:2] + s * loc_xy[..., 0] + c * loc_xy[..., 1]
    wz = np.asarray(base_z, float).reshape(n, 1) + loc_z
    verts = np.stack([wx, wy, wz], -1).reshape(-1, 3)
    attrs = np.concatenate([loc_xy, loc_z[..., None]], -1).reshape(-1, 3)
    faces = (_BOX_FACES[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    obj = np.repeat(np.asarray(obj, np.int32).reshape(-1), 12)
    return Mesh.make(verts, faces, cls, obj, part, attrs)


def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon (P, 2) -> (P - 2, 3) vertex indices."""
    poly = np.asarray(poly, float)
    n = len(poly)
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    idx = list(range(n)) if area2 >= 0 else list(range(n))[::-1]
    tris: list[list[int]] = []

    def cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    guard = 0
    while len(idx) > 3 and guard < 10 * n:
        guard += 1
        m = len(idx)
        for k in range(m):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % m]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex or degenerate corner
            ok = True
            for j in idx:
                if j in (i0, i1, i2):
                    continue
                p = poly[j]
                if cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0:
                    ok = False
                    break
            if ok:
                tris.append([i0, i1, i2])
                idx.pop(k)
                break
        else:  # no ear found (numerically degenerate polygon): fan the rest
            break
    for k in range(1, len(idx) - 1):
        tris.append([idx[0], idx[k], idx[k + 1]])
    return np.array(tris, np.int64).reshape(-1, 3)


def terrain_mesh(terrain: Terrain) -> tuple[np.ndarray, np.ndarray]:
    """Indexed grid mesh of a `Terrain`: vertices (V, 3) float32, faces (F, 3) int32.

    Vertices sit at the raster cell centres plus a border row/column on the raster edge with the
    edge heights, so the mesh equals the bilinear `Terrain.height` at every sample and covers
    the whole raster extent.
    """
    z = np.asarray(terrain.heights_m, np.float32)
    h, w = z.shape
    res = float(terrain.res_m)
    xs = terrain.xmin + np.concatenate([[0.0], (np.arange(w) + 0.5) * res, [w * res]])
    ys = terrain.ymax - np.concatenate([[0.0], (np.arange(h) + 0.5) * res, [h * res]])
    zp = np.pad(z, 1, mode="edge")
    H, W = zp.shape
    verts = np.empty((H, W, 3), np.float32)
    verts[..., 0] = xs[None, :]
    verts[..., 1] = ys[:, None]
    verts[..., 2] = zp
    i = np.arange(H * W, dtype=np.int32).reshape(H, W)
    a, b = i[:-1, :-1], i[:-1, 1:]
    c, d = i[1:, 1:], i[1:, :-1]
    # split each cell along the diagonal whose ends differ least in height
    diag_ac = np.abs(zp[:-1, :-1] - zp[1:, 1:]) <= np.abs(zp[:-1, 1:] - zp[1:, :-1])
    t1 = np.where(diag_ac[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1))
    t2 = np.where(diag_ac[..., None], np.stack([a, c, d], -1), np.stack([b, c, d], -1))
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)]).astype(np.int32)
    return verts.reshape(-1, 3), faces


def building_meshes(town: Town) -> Mesh:
    """Walls (one quad per footprint edge) and ear-clipped flat roofs of every building."""
    b = town.buildings
    walls_v, walls_a, roofs = [], [], []
    wall_obj, wall_style = [], []
    for k, fp in enumerate(b.footprints):
        fp = np.asarray(fp, float)
        base = float(b.base_z_m[k])
        top = base + float(b.height_m[k])
        p0, p1 = fp, np.roll(fp, -1, axis=0)
        length = np.linalg.norm(p1 - p0, axis=1)
        keep = length > 1e-6
        p0, p1, length = p0[keep], p1[keep], length[keep]
        m = len(p0)
        zb, zt = np.full(m, base), np.full(m, top)
        quad = np.stack(
            [np.c_[p0, zb], np.c_[p1, zb], np.c_[p1, zt], np.c_[p0, zt]], 1
        )  # (m, 4, 3)
        hh = top - base
        zero = np.zeros(m)
        att = np.stack(
            [np.c_[zero, zero, length], np.c_[length, zero, length],
             np.c_[length, zero + hh, length], np.c_[zero, zero + hh, length]], 1,
        )  # fmt: skip
        walls_v.append(quad.reshape(-1, 3))
        walls_a.append(att.reshape(-1, 3))
        wall_obj.append(np.full(m, k))
        wall_style.append(np.full(m, int(b.facade_style[k])))
        # roof: ear clipping; uv in the building frame (centroid, longest edge direction)
        tri = triangulate_polygon(fp)
        e = np.roll(fp, -1, axis=0) - fp
        j = int(np.argmax(np.linalg.norm(e, axis=1)))
        ux = e[j] / max(np.linalg.norm(e[j]), 1e-9)
        uy = np.array([-ux[1], ux[0]])
        rel = fp - fp.mean(0)
        uv = np.c_[rel @ ux, rel @ uy, np.zeros(len(fp))]
        roofs.append(
            Mesh.make(
                np.c_[fp, np.full(len(fp), top)],
                tri,
                CLASSES["building"],
                k,
                PARTS["roof"],
                uv,
                style=int(b.roof_style[k]),
            )  # fmt: skip
        )
    meshes = list(roofs)
    if walls_v:
        nq = sum(len(o) for o in wall_obj)
        quad_faces = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
        faces = (quad_faces[None] + 4 * np.arange(nq)[:, None, None]).reshape(-1, 3)
        meshes.append(
            Mesh.make(
                np.concatenate(walls_v), faces, CLASSES["building"],
                np.repeat(np.concatenate(wall_obj), 2), PARTS["wall"],
                np.concatenate(walls_a), style=np.repeat(np.concatenate(wall_style), 2),
            )
        )  # fmt: skip
    return Mesh.concat(meshes)


def tree_geometry(town: Town) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tree: ground z, canopy centre (T, 3), canopy semi-axes (T, 3)."""
    tr = town.trees
    xy = np.asarray(tr.xy, float).reshape(-1, 2)
    g = np.asarray(town.terrain.height(xy[:, 0], xy[:, 1]), float).reshape(-1)
    cz = g + np.asarray(tr.trunk_height_m) + np.asarray(tr.canopy_half_height_m)
    centre = np.c_[xy, cz]
    r = np.asarray(tr.canopy_radius_m, float)
    axes = np.c_[r, r, np.asarray(tr.canopy_half_height_m, float)]
    return g, centre, axes


def tree_meshes(town: Town) -> Mesh:
    """Trunk cylinders and icosphere canopies of every tree."""
    tr = town.trees
    n = len(np.asarray(tr.xy).reshape(-1, 2))
    if n == 0:
        return Mesh.concat([])
    g, centre, axes = tree_geometry(town)
    top = g + np.asarray(tr.trunk_height_m) + 0.6 * np.asarray(tr.canopy_half_height_m)
    trunks = _cylinders(centre[:, :2], g - BURY_M, top, tr.trunk_radius_m, TRUNK_SIDES, False,
                        CLASSES["trunk"], np.arange(n), PARTS["trunk"])  # fmt: skip
    sv, sf = _icosphere(CANOPY_SUBDIV)
    verts = (sv[None] * axes[:, None, :] + centre[:, None, :]).reshape(-1, 3)
    faces = (sf[None] + len(sv) * np.arange(n)[:, None, None]).reshape(-1, 3)
    obj = np.repeat(np.arange(n), len(sf))
    canopy = Mesh.make(
        verts, faces, CLASSES["tree"], obj, PARTS["canopy"], np.zeros((len(verts), 3))
    )
    return Mesh.concat([trunks, canopy])


def pole_meshes(town: Town) -> Mesh:
    """Capped pole cylinders and the sign plates of the sign posts."""
    po = town.poles
    xy = np.asarray(po.xy, float).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return Mesh.concat([])
    g = np.asarray(town.terrain.height(xy[:, 0], xy[:, 1]), float).reshape(-1)
    height = np.asarray(po.height_m, float)
    poles = _cylinders(xy, g - BURY_M, g + height, po.radius_m, POLE_SIDES, True,
                       CLASSES["pole"], np.arange(n), PARTS["pole"])  # fmt: skip
    sel = np.flatnonzero(np.asarray(po.sign, bool))
    if len(sel) == 0:
        return poles
    yaw = np.asarray(po.sign_yaw, float)[sel]
    nrm = np.c_[np.cos(yaw), np.sin(yaw)]
    centre = xy[sel] + nrm * (np.asarray(po.radius_m, float)[sel, None] + SIGN_THICKNESS_M)
    zc = g[sel] + height[sel] - SIGN_SIZE_M / 2 - 0.05
    half = [SIGN_THICKNESS_M / 2, SIGN_SIZE_M / 2]
    signs = _boxes(centre, yaw, zc, [0.0, 0.0], half, -SIGN_SIZE_M / 2, SIGN_SIZE_M / 2,
                   CLASSES["sign"], sel, PARTS["sign"])  # fmt: skip
    return Mesh.concat([poles, signs])


def car_meshes(cars: Cars | None, terrain: Terrain) -> Mesh:
    """Boxes of a car set standing on the terrain: body, cabin and 4 wheels per car."""
    if cars is None or len(np.asarray(cars.xy).reshape(-1, 2)) == 0:
        return Mesh.concat([])
    xy = np.asarray(cars.xy, float).reshape(-1, 2)
    n = len(xy)
    yaw = np.asarray(cars.yaw, float).reshape(n)
    size = np.asarray(cars.size_m, float).reshape(n, 3)
    L, W, H = size[:, 0], size[:, 1], size[:, 2]
    # stand on the lowest terrain point under the centre and the four corners
    c, s = np.cos(yaw), np.sin(yaw)
    zs = [terrain.height(xy[:, 0], xy[:, 1])]
    for sl, sw in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        px = xy[:, 0] + sl * L / 2 * c - sw * W / 2 * s
        py = xy[:, 1] + sl * L / 2 * s + sw * W / 2 * c
        zs.append(terrain.height(px, py))
    base = np.min(np.stack([np.asarray(z, float).reshape(n) for z in zs]), 0)
    idx = np.arange(n)
    z_body = 0.55 * H
    meshes = [
        _boxes(xy, yaw, base, np.zeros((n, 2)), np.c_[L / 2, W / 2], np.full(n, 0.28), z_body,
               CLASSES["car"], idx, PARTS["car_body"]),
        _boxes(xy, yaw, base, np.c_[-0.06 * L, np.zeros(n)], np.c_[0.27 * L, 0.44 * W], z_body,
               H, CLASSES["car"], idx, PARTS["car_cabin"]),
    ]  # fmt: skip
    for sl in (1, -1):
        for sw in (1, -1):
            off = np.c_[sl * 0.32 * L, sw * (W / 2 - 0.13)]
            meshes.append(
                _boxes(xy, yaw, base - 0.05, off, np.c_[np.full(n, 0.31), np.full(n, 0.12)],
                       np.zeros(n), np.full(n, 0.63), CLASSES["car"], idx, PARTS["car_wheel"])
            )  # fmt: skip
    return Mesh.concat(meshes)


def concat_cars(a: Cars | None, b: Cars | None) -> Cars:
    """The cars of both sets (either may be None or empty), ``a`` first."""
    sets = [c for c in (a, b) if c is not None and len(np.asarray(c.xy).reshape(-1, 2))]
    if not sets:
        return Cars(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3), np.float32))
    return Cars(
        xy=np.concatenate([np.asarray(c.xy, float).reshape(-1, 2) for c in sets]),
        yaw=np.concatenate([np.asarray(c.yaw, float).reshape(-1) for c in sets]),
        size_m=np.concatenate([np.asarray(c.size_m, float).reshape(-1, 3) for c in sets]),
        colour=np.concatenate([np.asarray(c.colour, np.float32).reshape(-1, 3) for c in sets]),
    )

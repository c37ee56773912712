"""One ray caster for every sensor of the synthetic world (camera, LiDAR, satellite).

`SceneCaster(town)` turns a :class:`~sibcl_fg.synth.world.Town` into triangle meshes
and an Embree (embreex) BVH:

- terrain: an indexed grid mesh through the `town.terrain` samples (cell centres), padded to
  the town extent with the border values (as `Terrain.height` clamps); each cell is split along
  the diagonal whose ends differ least in height, so curbs keep a clean step;
- buildings: prisms, walls from `base_z_m` to `base_z_m + height_m` and an ear-clipped flat roof;
- trees: a 10-sided trunk from below the ground into the canopy, and an ellipsoidal canopy (a
  scaled icosphere) centred at `ground + trunk_height + canopy_half_height`;
- poles: 8-sided cylinders with a top cap, and a 0.6 x 0.6 x 0.04 m sign plate whose face
  normal points along `sign_yaw`;
- cars: a body box, a smaller cabin box and four wheel boxes, standing on the terrain.

Every triangle carries a class id (`world.CLASSES`), an object index and a part id (`PARTS`);
terrain hits take the class of `town.ground_class` at the hit point. Vertices carry 3 surface
coordinates (`Hits.uvw`, meaning by part, see `Hits`) that the procedural textures of
`materials.py` read, so that every view sees the same texture at the same world point.

Cars given per call (`dynamic`, moving traffic at one instant) go into a small extra scene built
for that call; the nearest hit of the static and the dynamic scene wins.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from sibcl_fg.synth.world import CLASSES, Cars, Town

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
CHUNK_RAYS = 1 << 20  # rays per embree call, bounds the temporary memory


@dataclass
class Hits:
    """Nearest hits of a ray set; misses have t = inf, class 0 (void), obj -1, part 0.

    `uvw` holds surface coordinates (float32, metres unless noted) by part:

    - wall: (s, h, L): s along the wall from its start corner (footprint vertex order),
      h above the building base, L the wall length;
    - roof: (u, v, 0): position in the building frame (origin at the footprint centroid,
      u along the footprint's longest edge, v to its left);
    - trunk / pole: (angle (rad) around the axis, h above the ground, 0);
    - sign: (a, b, h): a along the plate normal (a > 0 on the front face), b across the plate,
      h above the plate centre;
    - car parts: (along, across, h) in the car frame (origin on the ground under the centre,
      along = forward);
    - terrain, canopy: zeros (use `xyz`).
    """

    t: np.ndarray  # (N,) float32, m, distance along the ray, inf on miss
    xyz: np.ndarray  # (N, 3) float64, m, hit point in the town's ENU frame, nan on miss
    normal: np.ndarray  # (N, 3) float32, unit normal facing the ray origin, 0 on miss
    class_id: np.ndarray  # (N,) uint8, CLASSES id, 0 (void) on miss
    obj_id: np.ndarray  # (N,) int32: building / tree / pole / car index, -1 for terrain, miss
    part: np.ndarray  # (N,) uint8, PARTS id
    uvw: np.ndarray  # (N, 3) float32, surface coordinates (see the class docstring)
    style: np.ndarray  # (N,) int16, facade_style (walls) or roof_style (roofs), else -1
    colour: np.ndarray  # (N, 3) float32, RGB of the car hit (Cars.colour), else 0
    dynamic: np.ndarray  # (N,) bool, the hit is a car of the per-call `dynamic` set

    @property
    def hit(self) -> np.ndarray:
        """(N,) bool, the ray hit something within its range."""
        return np.isfinite(self.t)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def take(self, index: np.ndarray) -> Hits:
        """The hits at `index` (bool mask or integer indices)."""
        return Hits(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})

    @staticmethod
    def empty(n: int) -> Hits:
        return Hits(
            t=np.full(n, np.inf, np.float32),
            xyz=np.full((n, 3), np.nan),
            normal=np.zeros((n, 3), np.float32),
            class_id=np.zeros(n, np.uint8),
            obj_id=np.full(n, -1, np.int32),
            part=np.zeros(n, np.uint8),
            uvw=np.zeros((n, 3), np.float32),
            style=np.full(n, -1, np.int16),
            colour=np.zeros((n, 3), np.float32),
            dynamic=np.zeros(n, bool),
        )


# --------------------------------------------------------------------------------------------
# Mesh building blocks (vectorised over objects).
# --------------------------------------------------------------------------------------------
@dataclass
class _Mesh:
    """Triangles with per-face labels and per-vertex surface coordinates."""

    verts: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    cls: np.ndarray  # (F,) uint8
    obj: np.ndarray  # (F,) int32
    part: np.ndarray  # (F,) uint8
    style: np.ndarray  # (F,) int16
    attrs: np.ndarray  # (V, 3) float32

    @staticmethod
    def make(verts, faces, cls, obj, part, attrs, style=None) -> _Mesh:
        nf = len(faces)
        return _Mesh(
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
    def concat(meshes: list[_Mesh]) -> _Mesh:
        meshes = [m for m in meshes if len(m.faces)]
        if not meshes:
            return _Mesh.make(np.zeros((0, 3)), np.zeros((0, 3)), 0, -1, 0, np.zeros((0, 3)))
        offsets = np.cumsum([0] + [len(m.verts) for m in meshes[:-1]])
        return _Mesh(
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


def _cylinders(xy, z0, z1, radius, sides: int, cap: bool, cls, obj, part) -> _Mesh:
    """Vertical cylinders (n objects) with side walls and an optional top cap.

    Vertex attrs: (angle, h above z0 + BURY_M (i.e. above the ground), 0); the seam is doubled so
    that the angle does not wrap inside a face.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return _Mesh.concat([])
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
    return _Mesh.make(verts, faces, cls, obj, part, attrs)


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


def _boxes(cxy, yaw, base_z, offset, half_lw, z0, z1, cls, obj, part) -> _Mesh:
    """Oriented boxes (n): centre `cxy + R(yaw) offset`, half sizes `half_lw`, z in [z0, z1] above
    `base_z`. Vertex attrs: (along, across, h) in the box owner's frame (origin at cxy, base_z).
    """
    cxy = np.asarray(cxy, float).reshape(-1, 2)
    n = len(cxy)
    if n == 0:
        return _Mesh.concat([])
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
    return _Mesh.make(verts, faces, cls, obj, part, attrs)


def triangulate_polygon(poly: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon (P, 2) -> (P - 2, 3) vertex indices."""
    poly = np.asarray(poly, float)
    n = len(poly)
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    idx = list(range(n)) if area2 >= 0 else list(range(n))[::-1]
    tris: list[list[int]] = []

    def cross(o, a, b) -> float:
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


def terrain_mesh(terrain) -> tuple[np.ndarray, np.ndarray]:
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


def _building_meshes(town: Town) -> _Mesh:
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
            _Mesh.make(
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
            _Mesh.make(
                np.concatenate(walls_v), faces, CLASSES["building"],
                np.repeat(np.concatenate(wall_obj), 2), PARTS["wall"],
                np.concatenate(walls_a), style=np.repeat(np.concatenate(wall_style), 2),
            )
        )  # fmt: skip
    return _Mesh.concat(meshes)


def _tree_geometry(town: Town) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per tree: ground z, canopy centre (T, 3), canopy semi-axes (T, 3)."""
    tr = town.trees
    xy = np.asarray(tr.xy, float).reshape(-1, 2)
    g = np.asarray(town.terrain.height(xy[:, 0], xy[:, 1]), float).reshape(-1)
    cz = g + np.asarray(tr.trunk_height_m) + np.asarray(tr.canopy_half_height_m)
    centre = np.c_[xy, cz]
    r = np.asarray(tr.canopy_radius_m, float)
    axes = np.c_[r, r, np.asarray(tr.canopy_half_height_m, float)]
    return g, centre, axes


def _tree_meshes(town: Town) -> _Mesh:
    tr = town.trees
    n = len(np.asarray(tr.xy).reshape(-1, 2))
    if n == 0:
        return _Mesh.concat([])
    g, centre, axes = _tree_geometry(town)
    top = g + np.asarray(tr.trunk_height_m) + 0.6 * np.asarray(tr.canopy_half_height_m)
    trunks = _cylinders(centre[:, :2], g - BURY_M, top, tr.trunk_radius_m, TRUNK_SIDES, False,
                        CLASSES["trunk"], np.arange(n), PARTS["trunk"])  # fmt: skip
    sv, sf = _icosphere(CANOPY_SUBDIV)
    verts = (sv[None] * axes[:, None, :] + centre[:, None, :]).reshape(-1, 3)
    faces = (sf[None] + len(sv) * np.arange(n)[:, None, None]).reshape(-1, 3)
    obj = np.repeat(np.arange(n), len(sf))
    canopy = _Mesh.make(
        verts, faces, CLASSES["tree"], obj, PARTS["canopy"], np.zeros((len(verts), 3))
    )
    return _Mesh.concat([trunks, canopy])


def _pole_meshes(town: Town) -> _Mesh:
    po = town.poles
    xy = np.asarray(po.xy, float).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return _Mesh.concat([])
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
    return _Mesh.concat([poles, signs])


def car_meshes(cars: Cars | None, terrain) -> _Mesh:
    """Boxes of a car set standing on the terrain: body, cabin and 4 wheels per car."""
    if cars is None or len(np.asarray(cars.xy).reshape(-1, 2)) == 0:
        return _Mesh.concat([])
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
    return _Mesh.concat(meshes)


def _concat_cars(a: Cars | None, b: Cars | None) -> Cars:
    sets = [c for c in (a, b) if c is not None and len(np.asarray(c.xy).reshape(-1, 2))]
    if not sets:
        return Cars(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3), np.float32))
    return Cars(
        xy=np.concatenate([np.asarray(c.xy, float).reshape(-1, 2) for c in sets]),
        yaw=np.concatenate([np.asarray(c.yaw, float).reshape(-1) for c in sets]),
        size_m=np.concatenate([np.asarray(c.size_m, float).reshape(-1, 3) for c in sets]),
        colour=np.concatenate([np.asarray(c.colour, np.float32).reshape(-1, 3) for c in sets]),
    )


def _threads() -> int:
    try:
        return max(1, min(4, len(os.sched_getaffinity(0))))
    except AttributeError:  # pragma: no cover (not Linux)
        return max(1, min(4, os.cpu_count() or 1))


class _EmbreeMeshScene:
    """An embree scene of `_Mesh`es (geometry ids in the order given)."""

    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray]]):
        self.scene = rtcs.EmbreeScene()
        self.n_geoms = 0
        for verts, faces in meshes:
            if len(faces) == 0:
                continue
            TriangleMesh(
                self.scene,
                np.ascontiguousarray(verts, np.float32),
                np.ascontiguousarray(faces, np.int32),
            )
            self.n_geoms += 1
        # commit now (a 1-ray query) so that later threaded queries never race on the build
        self.scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32))

    def run(self, o: np.ndarray, d: np.ndarray, tfar: np.ndarray, occluded: bool = False):
        """Intersect (dict of arrays) or occlusion (bool array) for float32 rays, chunked."""
        n = len(o)
        nthr = _threads() if n >= 20000 else 1
        step = max(1, min(CHUNK_RAYS, -(-n // nthr)))
        sl = [slice(i, min(n, i + step)) for i in range(0, n, step)]
        query = "OCCLUDED" if occluded else "INTERSECT"

        def one(s: slice):
            if occluded:
                return self.scene.run(o[s], d[s], query=query, dists=tfar[s]) == 0
            return self.scene.run(o[s], d[s], query=query, dists=tfar[s], output=1)

        if n == 0:
            if occluded:
                return np.zeros(0, bool)
            z = np.zeros(0, np.float32)
            i = np.zeros(0, np.int32)
            return {
                "tfar": z,
                "primID": i,
                "geomID": i,
                "Ng": np.zeros((0, 3), np.float32),
                "u": z,
                "v": z,
            }
        if len(sl) == 1:
            outs = [one(sl[0])]
        else:
            with ThreadPoolExecutor(min(nthr, len(sl))) as ex:
                outs = list(ex.map(one, sl))
        if occluded:
            return np.concatenate(outs) if outs else np.zeros(0, bool)
        return {
            k: np.concatenate([r[k] for r in outs])
            for k in ("tfar", "primID", "geomID", "Ng", "u", "v")
        }


class SceneCaster:
    """Ray caster over a town's static geometry, plus per-call dynamic cars.

    `cars` are extra static cars (e.g. `town.satellite_cars` for the satellite view, with
    `include_parked_cars=False`); `self.static_cars` is the car set that car hits of the static
    scene index (parked cars first when included, then `cars`).
    """

    def __init__(self, town: Town, include_parked_cars: bool = True, cars: Cars | None = None):
        self.town = town
        self.static_cars = _concat_cars(town.parked_cars if include_parked_cars else None, cars)
        tv, tf = terrain_mesh(town.terrain)
        self._terrain_faces = len(tf)
        self.objects = _Mesh.concat(
            [
                _building_meshes(town),
                _tree_meshes(town),
                _pole_meshes(town),
                car_meshes(self.static_cars, town.terrain),
            ]
        )
        self._scene = _EmbreeMeshScene([(tv, tf), (self.objects.verts, self.objects.faces)])
        self.n_triangles = len(tf) + len(self.objects.faces)
        # ground class raster lookup
        xmin, ymin, xmax, ymax = town.extent
        gh, gw = town.ground_class.shape
        self._g_res = ((xmax - xmin) / gw, (ymax - ymin) / gh)
        # analytic normals of canopies, trunks and poles
        _, self._tree_centre, self._tree_axes = _tree_geometry(town)
        self._pole_xy = np.asarray(town.poles.xy, float).reshape(-1, 2)

    # ----------------------------------------------------------------------------------------
    def ground_class_at(self, x: np.ndarray, y: np.ndarray, smooth: bool = True) -> np.ndarray:
        """`town.ground_class` at local x, y (clamped to the raster).

        `smooth=False`: the class of the cell that holds the point. `smooth=True` (what the
        hits use): the class with the largest bilinear weight among the 4 nearest cell
        centres, which equals the cell's class at its centre but draws class boundaries as
        smooth curves instead of 0.1 m staircases (seen up close by the camera).
        """
        xmin, _, _, ymax = self.town.extent
        g = self.town.ground_class
        gh, gw = g.shape
        fc = (np.asarray(x, np.float64) - xmin) / self._g_res[0]
        fr = (ymax - np.asarray(y, np.float64)) / self._g_res[1]
        if not smooth:
            c = np.clip(np.floor(fc), 0, gw - 1).astype(np.int64)
            r = np.clip(np.floor(fr), 0, gh - 1).astype(np.int64)
            return g[r, c]
        fc = np.clip(fc - 0.5, 0, gw - 1.000001)
        fr = np.clip(fr - 0.5, 0, gh - 1.000001)
        c0, r0 = np.floor(fc).astype(np.int64), np.floor(fr).astype(np.int64)
        ac, ar = (fc - c0).astype(np.float32), (fr - r0).astype(np.float32)
        cls = np.stack([g[r0, c0], g[r0, c0 + 1], g[r0 + 1, c0], g[r0 + 1, c0 + 1]])
        w = np.stack([(1 - ac) * (1 - ar), ac * (1 - ar), (1 - ac) * ar, ac * ar])
        score = np.stack([((cls == cls[k]) * w).sum(0) for k in range(4)])
        best = np.argmax(score, axis=0)
        return np.take_along_axis(cls, best[None], 0)[0]

    @staticmethod
    def _prep(origins, dirs, max_range):
        o = np.ascontiguousarray(np.asarray(origins, np.float64).reshape(-1, 3))
        d = np.asarray(dirs, np.float64).reshape(-1, 3)
        d = d / np.maximum(np.sqrt(np.einsum("ij,ij->i", d, d)), 1e-30)[:, None]
        if o.shape[0] == 1 and d.shape[0] > 1:
            o = np.broadcast_to(o, d.shape)
        tfar = np.broadcast_to(np.asarray(max_range, np.float32), (len(d),))
        return o, np.ascontiguousarray(d), np.ascontiguousarray(tfar, np.float32)

    def occluded(
        self,
        origins: np.ndarray,
        dirs: np.ndarray,
        max_range: float | np.ndarray = np.inf,
        dynamic: Cars | None = None,
    ) -> np.ndarray:
        """(N,) bool: something lies on the ray within `max_range` (m). For shadow rays."""
        o, d, tfar = self._prep(origins, dirs, max_range)
        o32, d32 = o.astype(np.float32), d.astype(np.float32)
        occ = self._scene.run(o32, d32, tfar.copy(), occluded=True)
        dyn = car_meshes(dynamic, self.town.terrain)
        if len(dyn.faces) and (~occ).any():
            free = np.flatnonzero(~occ)
            ds = _EmbreeMeshScene([(dyn.verts, dyn.faces)])
            occ[free] = ds.run(o32[free], d32[free], tfar[free].copy(), occluded=True)
        return occ

    def cast(
        self,
        origins: np.ndarray,
        dirs: np.ndarray,
        max_range: float | np.ndarray = np.inf,
        dynamic: Cars | None = None,
    ) -> Hits:
        """Nearest hits of rays (origins (N, 3) or (1, 3), dirs (N, 3), normalised here) within
        `max_range` (m, scalar or (N,)); `dynamic` cars (e.g. `town.moving_cars.at(t)`) are
        hit too; their hits have `dynamic` True and index `dynamic` in `obj_id`.
        """
        o, d, tfar = self._prep(origins, dirs, max_range)
        n = len(d)
        o32, d32 = o.astype(np.float32), d.astype(np.float32)
        res = self._scene.run(o32, d32, tfar.copy())
        hits = Hits.empty(n)
        prim, geom = res["primID"], res["geomID"]
        t = np.where(prim >= 0, res["tfar"], np.float32(np.inf)).astype(np.float32)
        is_dyn = np.zeros(n, bool)
        dyn = car_meshes(dynamic, self.town.terrain)
        if len(dyn.faces):
            ds = _EmbreeMeshScene([(dyn.verts, dyn.faces)])
            dres = ds.run(o32, d32, np.minimum(t, tfar).astype(np.float32))
            closer = (dres["primID"] >= 0) & (dres["tfar"] < t)
            is_dyn = closer
            t = np.where(closer, dres["tfar"], t).astype(np.float32)
            for k in ("primID", "geomID", "Ng", "u", "v"):
                res[k] = np.where(closer[:, None] if res[k].ndim == 2 else closer, dres[k], res[k])
            prim, geom = res["primID"], res["geomID"]
        ok = prim >= 0
        hits.t = t
        hits.dynamic = is_dyn & ok
        if not ok.any():
            return hits
        # full-array arithmetic (misses fixed up afterwards) is faster than gathering the hits
        xyz = o + np.where(ok, t, 0).astype(np.float64)[:, None] * d
        xyz[~ok] = np.nan
        hits.xyz = xyz
        ng = res["Ng"].astype(np.float32)
        # terrain hits
        is_ter = ok & ~is_dyn & (geom == 0)
        if is_ter.any():
            hits.class_id[is_ter] = self.ground_class_at(xyz[is_ter, 0], xyz[is_ter, 1])
            hits.part[is_ter] = PARTS["terrain"]
        # object hits (static object mesh, or the dynamic car mesh)
        for mesh, sel, dyn_flag in (
            (self.objects, ok & ~is_ter & ~is_dyn, False),
            (dyn, ok & is_dyn, True),
        ):
            oi = np.flatnonzero(sel)
            if len(oi) == 0:
                continue
            f = prim[oi]
            hits.class_id[oi] = mesh.cls[f]
            hits.obj_id[oi] = mesh.obj[f]
            hits.part[oi] = mesh.part[f]
            hits.style[oi] = mesh.style[f]
            u = res["u"][oi][:, None]
            v = res["v"][oi][:, None]
            a = mesh.attrs[mesh.faces[f]]  # (n, 3, 3)
            hits.uvw[oi] = (1 - u - v) * a[:, 0] + u * a[:, 1] + v * a[:, 2]
            is_car = mesh.cls[f] == CLASSES["car"]
            if is_car.any():
                cars = dynamic if dyn_flag else self.static_cars
                col = np.asarray(cars.colour, np.float32).reshape(-1, 3)
                hits.colour[oi[is_car]] = col[mesh.obj[f[is_car]]]
            # smooth normals for canopies (ellipsoid) and the sides of trunks and poles
            part, obj = hits.part[oi], hits.obj_id[oi]
            m = part == PARTS["canopy"]
            if m.any():
                c, ax = self._tree_centre[obj[m]], self._tree_axes[obj[m]]
                ng[oi[m]] = (xyz[oi[m]] - c) / ax**2
            for pid, centres in (
                (PARTS["trunk"], self._tree_centre[:, :2]),
                (PARTS["pole"], self._pole_xy),
            ):
                m = part == pid
                if m.any():
                    m &= np.abs(ng[oi, 2]) < 0.5 * np.sqrt(np.einsum("ij,ij->i", ng[oi], ng[oi]))
                    k = oi[m]
                    ng[k, :2] = xyz[k, :2] - centres[obj[m]]
                    ng[k, 2] = 0
        norm = np.sqrt(np.einsum("ij,ij->i", ng, ng))
        ng /= np.maximum(norm, np.float32(1e-30))[:, None]
        flip = np.einsum("ij,ij->i", ng, d) > 0
        ng[flip] *= -1
        hits.normal = ng
        return hits

"""One ray caster for every sensor of the synthetic world (camera, LiDAR, satellite).

`SceneCaster(town)` turns a :class:`~sibcl_fg.synth.world.Town` into the labelled triangle
meshes of `meshes.py` and an Embree (embreex) BVH. Every hit carries the class id, object
index and part id (`PARTS`) of its triangle; terrain hits take the class of
`town.ground_class` at the hit point. Surface coordinates (`Hits.uvw`) are interpolated from
the triangle's vertices, so that the procedural textures of `materials.py` see the same
texture at the same world point in every view.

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

from sibcl_fg.synth.meshes import (
    PARTS,
    SIGN_SIZE_M,
    SIGN_THICKNESS_M,
    Mesh,
    building_meshes,
    car_meshes,
    concat_cars,
    pole_meshes,
    terrain_mesh,
    tree_geometry,
    tree_meshes,
    triangulate_polygon,
)
from sibcl_fg.synth.world import CLASSES, Cars, Town

__all__ = [
    "CHUNK_RAYS",
    "PARTS",
    "SIGN_SIZE_M",
    "SIGN_THICKNESS_M",
    "Hits",
    "SceneCaster",
    "car_meshes",
    "terrain_mesh",
    "triangulate_polygon",
]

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


def _threads() -> int:
    try:
        return max(1, min(4, len(os.sched_getaffinity(0))))
    except AttributeError:  # pragma: no cover (not Linux)
        return max(1, min(4, os.cpu_count() or 1))


class _EmbreeMeshScene:
    """An embree scene of `Mesh`es (geometry ids in the order given)."""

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

    def __init__(
        self, town: Town, include_parked_cars: bool = True, cars: Cars | None = None
    ) -> None:
        self.town = town
        self.static_cars = concat_cars(town.parked_cars if include_parked_cars else None, cars)
        tv, tf = terrain_mesh(town.terrain)
        self._terrain_faces = len(tf)
        self.objects = Mesh.concat(
            [
                building_meshes(town),
                tree_meshes(town),
                pole_meshes(town),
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
        _, self._tree_centre, self._tree_axes = tree_geometry(town)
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
        o32, d32 = o.astype(np.float32), d.astype(np.float32)
        res, t, is_dyn, dyn = self._nearest(o32, d32, tfar, dynamic)
        hits = Hits.empty(len(d))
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
        is_ter = ok & ~is_dyn & (geom == 0)
        if is_ter.any():
            hits.class_id[is_ter] = self.ground_class_at(xyz[is_ter, 0], xyz[is_ter, 1])
            hits.part[is_ter] = PARTS["terrain"]
        # object hits (static object mesh, or the dynamic car mesh)
        for mesh, sel, cars in (
            (self.objects, ok & ~is_ter & ~is_dyn, self.static_cars),
            (dyn, ok & is_dyn, dynamic),
        ):
            oi = np.flatnonzero(sel)
            if len(oi) == 0:
                continue
            _label_object_hits(hits, res, mesh, oi, cars)
            self._smooth_normals(ng, xyz, hits, oi)
        hits.normal = _facing(ng, d)
        return hits

    def _nearest(
        self, o32: np.ndarray, d32: np.ndarray, tfar: np.ndarray, dynamic: Cars | None
    ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, Mesh]:
        """The nearer of the static and the dynamic scene's hits: (embree results, t (inf on
        miss), hit is a dynamic car, the dynamic car mesh)."""
        res = self._scene.run(o32, d32, tfar.copy())
        prim = res["primID"]
        t = np.where(prim >= 0, res["tfar"], np.float32(np.inf)).astype(np.float32)
        is_dyn = np.zeros(len(d32), bool)
        dyn = car_meshes(dynamic, self.town.terrain)
        if len(dyn.faces):
            ds = _EmbreeMeshScene([(dyn.verts, dyn.faces)])
            dres = ds.run(o32, d32, np.minimum(t, tfar).astype(np.float32))
            closer = (dres["primID"] >= 0) & (dres["tfar"] < t)
            is_dyn = closer
            t = np.where(closer, dres["tfar"], t).astype(np.float32)
            for k in ("primID", "geomID", "Ng", "u", "v"):
                res[k] = np.where(closer[:, None] if res[k].ndim == 2 else closer, dres[k], res[k])
        return res, t, is_dyn, dyn

    def _smooth_normals(self, ng: np.ndarray, xyz: np.ndarray, hits: Hits, oi: np.ndarray) -> None:
        """Analytic normals (in ``ng``) for canopies (ellipsoid) and the sides of trunks and
        poles, so that their facets do not show."""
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


def _label_object_hits(
    hits: Hits, res: dict[str, np.ndarray], mesh: Mesh, oi: np.ndarray, cars: Cars | None
) -> None:
    """Labels of the hits ``oi`` on ``mesh``: class, object, part, style, interpolated surface
    coordinates and, on cars, the colour of ``cars`` (the car set the mesh was built from)."""
    f = res["primID"][oi]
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
        col = np.asarray(cars.colour, np.float32).reshape(-1, 3)
        hits.colour[oi[is_car]] = col[mesh.obj[f[is_car]]]


def _facing(ng: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Unit normals (in place), turned to face the ray origins."""
    norm = np.sqrt(np.einsum("ij,ij->i", ng, ng))
    ng /= np.maximum(norm, np.float32(1e-30))[:, None]
    flip = np.einsum("ij,ij->i", ng, d) > 0
    ng[flip] *= -1
    return ng

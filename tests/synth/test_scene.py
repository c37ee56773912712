"""The shared ray caster: geometry, class ids, dynamic cars, chunking; materials."""

from __future__ import annotations

import numpy as np
import pytest

from sibcl_fg.synth import scene as scene_mod
from sibcl_fg.synth.materials import (
    CAMERA_APPEARANCE,
    SATELLITE_APPEARANCE,
    albedo,
    reflectance,
)
from sibcl_fg.synth.scene import PARTS, SceneCaster, terrain_mesh, triangulate_polygon
from sibcl_fg.synth.world import CLASSES, Cars


def down(caster, xy, dynamic=None, z0=1000.0):
    xy = np.asarray(xy, float).reshape(-1, 2)
    o = np.c_[xy, np.full(len(xy), z0)]
    return caster.cast(o, np.tile([0.0, 0.0, -1.0], (len(xy), 1)), dynamic=dynamic)


def raster_xy(town, cls_name, rng, n=200):
    """Centres of random ground-raster cells of a class."""
    r, c = np.nonzero(town.ground_class == CLASSES[cls_name])
    k = rng.choice(len(r), n)
    xmin, _, _, ymax = town.extent
    res = town.config.ground_res_m
    return np.c_[xmin + (c[k] + 0.5) * res, ymax - (r[k] + 0.5) * res]


def test_down_rays_hit_terrain_height(town, caster):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-59.9, 59.9, (5000, 2))
    h = down(caster, xy)
    ter = h.part == PARTS["terrain"]
    assert ter.mean() > 0.7
    z = town.terrain.height(xy[ter, 0], xy[ter, 1])
    assert np.max(np.abs(h.xyz[ter, 2] - z)) < 0.01
    np.testing.assert_allclose(h.t[ter], 1000.0 - h.xyz[ter, 2], atol=1e-3)
    # the mesh reaches the town's border
    corners = np.array([[-59.99, -59.99], [59.99, 59.99], [-59.99, 59.99]])
    assert down(caster, corners).hit.all()


def test_terrain_mesh_is_indexed_float32(town):
    v, f = terrain_mesh(town.terrain)
    h, w = town.terrain.heights_m.shape
    assert v.dtype == np.float32 and f.dtype == np.int32
    assert v.shape == ((h + 2) * (w + 2), 3) and f.shape == (2 * (h + 1) * (w + 1), 3)


def test_down_rays_hit_roofs(town, caster):
    b = town.buildings
    cent = np.array([fp.mean(0) for fp in b.footprints])
    h = down(caster, cent)
    assert (h.class_id == CLASSES["building"]).all() and (h.part == PARTS["roof"]).all()
    np.testing.assert_array_equal(h.obj_id, np.arange(len(cent)))
    np.testing.assert_allclose(h.xyz[:, 2], b.base_z_m + b.height_m, atol=1e-3)
    np.testing.assert_allclose(h.normal, np.tile([0, 0, 1.0], (len(cent), 1)), atol=1e-5)


def test_ground_classes_of_hits_match_the_raster(town, caster):
    rng = np.random.default_rng(1)
    for name in ("road", "marking", "crosswalk", "sidewalk", "grass", "parking", "curb"):
        xy = raster_xy(town, name, rng)
        h = down(caster, xy)
        ter = h.part == PARTS["terrain"]  # some lie under buildings, trees, cars or poles
        assert ter.mean() > 0.5, name
        assert (h.class_id[ter] == CLASSES[name]).all(), name
        assert (h.obj_id[ter] == -1).all()


def test_walls_trees_trunks_poles_cars(town, caster):
    # a horizontal ray towards the south wall of building 0 (centre (30, 30), 20 x 14 m)
    base0 = town.buildings.base_z_m[0]
    h = caster.cast(np.array([[30.0, 10.0, base0 + 4.0]]), np.array([[0.0, 1.0, 0.0]]))
    assert h.class_id[0] == CLASSES["building"] and h.part[0] == PARTS["wall"]
    np.testing.assert_allclose(h.xyz[0, 1], 23.0, atol=1e-3)
    np.testing.assert_allclose(h.uvw[0, 1], 4.0, atol=1e-3)  # height above base
    assert 0 <= h.uvw[0, 0] <= h.uvw[0, 2]  # along-wall coordinate within the wall
    np.testing.assert_allclose(h.normal[0], [0, -1, 0], atol=1e-5)  # faces the ray origin
    # trees: canopy from above, trunk from the side below the canopy
    tr = town.trees
    h = down(caster, tr.xy)
    assert (h.class_id == CLASSES["tree"]).all()
    np.testing.assert_array_equal(h.obj_id, np.arange(len(tr.xy)))
    g = town.terrain.height(tr.xy[:, 0], tr.xy[:, 1])
    top = g + tr.trunk_height_m + 2 * tr.canopy_half_height_m
    np.testing.assert_allclose(h.xyz[:, 2], top, atol=0.05)
    o = np.c_[tr.xy[:, 0] - 10.0, tr.xy[:, 1], g + 0.5 * tr.trunk_height_m]
    h = caster.cast(o, np.tile([1.0, 0, 0], (len(o), 1)))
    assert (h.class_id == CLASSES["trunk"]).all()
    np.testing.assert_allclose(h.xyz[:, 0], tr.xy[:, 0] - tr.trunk_radius_m, atol=0.02)
    # poles, and the sign plate (pole 2 has one facing yaw = pi, i.e. west)
    po = town.poles
    g = town.terrain.height(po.xy[:, 0], po.xy[:, 1])
    o = np.c_[po.xy[:, 0], po.xy[:, 1] - 5.0, g + 1.0]
    h = caster.cast(o, np.tile([0, 1.0, 0], (len(o), 1)))
    assert (h.class_id == CLASSES["pole"]).all()
    o = np.array([[po.xy[2, 0] - 5.0, po.xy[2, 1], g[2] + po.height_m[2] - 0.35]])
    h = caster.cast(o, np.array([[1.0, 0, 0]]))
    assert h.class_id[0] == CLASSES["sign"] and h.uvw[0, 0] > 0  # the front face
    # parked cars from above and from the side, with their colour
    cars = town.parked_cars
    h = down(caster, cars.xy)
    assert (h.class_id == CLASSES["car"]).all()
    np.testing.assert_array_equal(h.obj_id, np.arange(len(cars.xy)))
    np.testing.assert_allclose(h.colour, cars.colour)
    assert not h.dynamic.any()


def test_dynamic_cars_only_when_passed(town, caster):
    mc = town.moving_cars.at(0.0)
    h = down(caster, mc.xy)
    assert h.class_id[0] != CLASSES["car"]
    h = down(caster, mc.xy, dynamic=mc)
    assert h.class_id[0] == CLASSES["car"] and h.dynamic[0] and h.obj_id[0] == 0
    np.testing.assert_allclose(h.colour[0], mc.colour[0])
    # a static object in front of a dynamic car wins: cast from under a roof upwards
    b_cent = town.buildings.footprints[0].mean(0)
    fake = Cars(b_cent[None], np.zeros(1), np.array([[4.0, 2.0, 1.5]]), np.ones((1, 3), np.float32))
    h = down(caster, b_cent, dynamic=fake)
    assert h.class_id[0] == CLASSES["building"] and not h.dynamic[0]
    # shadow rays see dynamic cars too
    o = np.c_[mc.xy, [[town.terrain.height(mc.xy[:, 0], mc.xy[:, 1])[0] + 0.05]]]
    up = np.array([[0.0, 0.0, 1.0]])
    assert not caster.occluded(o, up)[0]
    assert caster.occluded(o, up, dynamic=mc)[0]


def test_satellite_car_set(town):
    sat = SceneCaster(town, include_parked_cars=False, cars=town.satellite_cars)
    h = down(sat, town.satellite_cars.xy)
    assert (h.class_id == CLASSES["car"]).all()
    np.testing.assert_allclose(h.colour, town.satellite_cars.colour)
    gone = town.parked_cars.xy[2]  # parked at drive time, absent from the satellite view
    assert down(sat, gone).class_id[0] != CLASSES["car"]


def test_misses_max_range_and_hits_fields(town, caster):
    o = np.array([[0.0, -2.0, 1.7], [0.0, -2.0, 1.7], [0.0, -2.0, 1.7]])
    d = np.array([[0, 0, 1.0], [0, 0, -2.0], [0, 0, -1.0]])  # sky, ground (unnormalised dir)
    h = caster.cast(o, d, max_range=np.array([100.0, 100.0, 0.5]))
    assert not h.hit[0] and h.class_id[0] == 0 and h.obj_id[0] == -1 and np.isinf(h.t[0])
    assert h.hit[1] and h.t[1] == pytest.approx(1.7 - town.terrain.height(0.0, -2.0), abs=1e-3)
    assert not h.hit[2]  # beyond its max range
    assert len(caster.cast(np.zeros((0, 3)), np.zeros((0, 3)))) == 0
    assert caster.occluded(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)
    rng = np.random.default_rng(2)
    o = np.c_[rng.uniform(-50, 50, (3000, 2)), np.full(3000, 1.7)]
    d = rng.normal(size=(3000, 3))
    h = caster.cast(o, d)
    nrm = h.normal[h.hit]
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    dn = d[h.hit] / np.linalg.norm(d[h.hit], axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", nrm, dn) <= 1e-6).all()  # normals face the ray origin


def test_chunked_threaded_cast_equals_single_call(town, caster, monkeypatch):
    rng = np.random.default_rng(3)
    o = np.c_[rng.uniform(-50, 50, (30000, 2)), rng.uniform(0.5, 20, 30000)]
    d = rng.normal(size=(30000, 3))
    a = caster.cast(o, d, dynamic=town.moving_cars.at(1.0))
    monkeypatch.setattr(scene_mod, "CHUNK_RAYS", 997)
    b = caster.cast(o, d, dynamic=town.moving_cars.at(1.0))
    for k in a.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


def test_triangulate_concave_polygon():
    L = np.array([[0, 0], [10, 0], [10, 4], [4, 4], [4, 10], [0, 10]], float)
    for poly in (L, L[::-1]):
        tri = triangulate_polygon(poly)
        assert tri.shape == (4, 3)
        p = poly[tri]
        a, b = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
        area = 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
        assert area.sum() == pytest.approx(64.0)


def test_materials_consistent_and_bounded(town, caster):
    rng = np.random.default_rng(4)
    xy = rng.uniform(-59, 59, (20000, 2))
    h = down(caster, xy)
    cam = albedo(h, town, CAMERA_APPEARANCE)
    sat = albedo(h, town, SATELLITE_APPEARANCE)
    for a in (cam, sat):
        assert a.shape == (len(xy), 3) and a.dtype == np.float32
        assert np.isfinite(a).all() and a.min() >= 0 and a.max() <= 1
    # same world texture in both views: brightness patterns correlate strongly on the road
    road = h.class_id == CLASSES["road"]
    assert np.corrcoef(cam[road].mean(1), sat[road].mean(1))[0, 1] > 0.95
    # markings are bright in both, and the canopy has another season in the satellite
    mark = h.class_id == CLASSES["marking"]
    for a in (cam, sat):
        assert a[mark].mean() > 3 * a[road].mean()
    tree = h.class_id == CLASSES["tree"]
    assert np.abs(cam[tree].mean(0) - sat[tree].mean(0)).max() > 0.03
    # deterministic
    np.testing.assert_array_equal(cam, albedo(h, town, CAMERA_APPEARANCE))
    r = reflectance(h)
    assert r.min() >= 0 and r.max() <= 1
    assert r[mark].mean() > 3 * r[road].mean()

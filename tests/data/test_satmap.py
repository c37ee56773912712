"""Satellite maps on the shared synthetic world: georeference, stitching, cache and errors."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from matplotlib.path import Path as PolyPath

from sibcl_fg.data.oxts import DataError, read_oxts_packet
from sibcl_fg.data.satmap import (
    GridTileMap,
    PatchMap,
    SatelliteCoverageError,
    XyzTileMap,
    center_crop,
    parse_grid_name,
)
from sibcl_fg.geometry.geodesy import latlon_to_pixel, pixel_to_latlon
from sibcl_fg.synth.export import satmap_gps_uv
from sibcl_fg.synth.world import CLASSES

BUILDING = CLASSES["building"]


# --------------------------------------------------------------------------- helpers
def _frames(root: Path, split: str = "train") -> list[tuple[str, str, str, float, float]]:
    """(date, drive, frame, lat, lon) of a split's frames."""
    out = []
    for line in (root / f"{split}_files.txt").read_text().splitlines():
        if not line.strip():
            continue
        date, drive, name = line.split()[0].split("/")
        o = read_oxts_packet(
            root / "raw_data" / date / drive / "oxts" / "data" / name.replace(".png", ".txt")
        )
        out.append((date, drive, name, float(o[0]), float(o[1])))
    return out


def _dist_to_outline(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) distance of points (N, 2) to a closed polygon's edges (P, 2)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    ap = xy[:, None, :] - a[None]
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)


def _main_mosaic(world: dict) -> dict:
    return next(t for t in world["towns"] if t["role"] == "main")["mosaic"]


def _stitched(root: Path, mosaic: dict) -> np.ndarray:
    """The main town's RGB mosaic, stitched here with plain cv2 + numpy."""
    t = 512
    x0, y0 = mosaic["px0"] // t, mosaic["py0"] // t
    nx, ny = mosaic["width"] // t, mosaic["height"] // t
    rows = []
    for j in range(ny):
        row = [
            cv2.imread(str(root / "tiles" / "18" / str(x0 + i) / f"{y0 + j}.png"))[..., ::-1]
            for i in range(nx)
        ]
        rows.append(np.concatenate(row, axis=1))
    return np.concatenate(rows, axis=0)


@pytest.fixture(scope="module")
def tiles(synth_root: Path) -> XyzTileMap:
    return XyzTileMap(synth_root / "tiles", 18, 2)


@pytest.fixture(scope="module")
def truth(synth_root: Path) -> XyzTileMap:
    return XyzTileMap(synth_root / "truth", 18, 2, suffix="_class.png", mode="raw")


# --------------------------------------------------------------------------- georeference
def test_building_footprints_land_on_building_pixels_of_a_crop(synth_town, truth):
    """Pixel centres of truth-class crops, mapped back to the town frame through the crop's
    georeference, fall inside the town's building footprints exactly where the truth says
    'building'; shifting the georeference by half a pixel or more makes it worse."""
    town, frame = synth_town
    offsets = [(du, dv) for du in (-1.0, -0.5, 0.0, 0.5, 1.0) for dv in (-1.0, -0.5, 0.0, 0.5, 1.0)]
    mismatch = dict.fromkeys(offsets, 0)
    n_band = 0
    for fp in town.buildings.footprints:
        c = fp.mean(axis=0)
        lat, lon, _ = frame.to_latlon(np.array([c[0], c[1], 0.0]))
        crop = truth.crop(float(lat), float(lon), 160)  # even size: reference at a corner
        g = crop.gamma
        uu, vv = np.meshgrid(np.arange(160.0), np.arange(160.0))
        la, lo = crop.uv_to_latlon(uu.ravel(), vv.ravel())
        xy0 = np.asarray(frame.to_local(la, lo))[:, :2]  # pixel centres in the town frame
        # only pixels within 4 px of the footprint's outline (where offsets matter)
        near = _dist_to_outline(xy0, fp) <= 4 * g
        xy0 = xy0[near]
        is_building = (crop.image == BUILDING).ravel()[near]
        n_band += len(xy0)
        poly = PolyPath(fp)
        for du, dv in offsets:  # the crop's pixels are affine in metres: u east, v south
            inside = poly.contains_points(xy0 + np.array([du * g, -dv * g]))
            mismatch[(du, dv)] += int((inside != is_building).sum())
    best = min(mismatch, key=mismatch.get)
    assert best == (0.0, 0.0), mismatch
    assert mismatch[(0.0, 0.0)] < 0.01 * n_band, (mismatch[(0.0, 0.0)], n_band)
    assert min(v for k, v in mismatch.items() if k != (0.0, 0.0)) > 2 * mismatch[(0.0, 0.0)]


def test_latlon_uv_roundtrip_and_center_within_half_pixel(tiles, synth_root):
    for _, _, _, lat, lon in _frames(synth_root)[:3]:
        for size in (512, 301):
            crop = tiles.crop(lat, lon, size)
            assert crop.image.shape == (size, size, 3) and crop.image.dtype == np.uint8
            c = (size - 1) / 2
            assert crop.c == (c, c)
            assert crop.gamma == pytest.approx(0.19583, abs=2e-5)
            # the reference point is the exact lat/lon of uv = c
            u, v = crop.latlon_to_uv(*crop.center_latlon)
            assert float(u) == pytest.approx(c, abs=1e-6) and float(v) == pytest.approx(c, abs=1e-6)
            # ... within half a pixel of the requested point
            u, v = crop.latlon_to_uv(lat, lon)
            assert abs(float(u) - c) <= 0.5 + 1e-9 and abs(float(v) - c) <= 0.5 + 1e-9
            la, lo = crop.uv_to_latlon(u, v)
            assert float(la) == pytest.approx(lat, abs=1e-10)
            assert float(lo) == pytest.approx(lon, abs=1e-10)
            # affine in the crop's local frame: u = c + x / gamma, v = c - y / gamma
            x, y, _ = crop.local_frame().to_local(lat, lon)
            assert float(u) == pytest.approx(c + x / crop.gamma, abs=1e-6)
            assert float(v) == pytest.approx(c - y / crop.gamma, abs=1e-6)


def test_crops_straddling_tiles_equal_the_stitched_mosaic(tiles, synth_root, synth_world):
    mosaic = _main_mosaic(synth_world)
    big = _stitched(synth_root, mosaic)
    rng = np.random.default_rng(0)
    for size in (512, 301, 700):
        for _ in range(4):
            # a point well inside the mosaic; windows of these sizes straddle tile edges
            gx = mosaic["px0"] + rng.uniform(size, mosaic["width"] - size)
            gy = mosaic["py0"] + rng.uniform(size, mosaic["height"] - size)
            lat, lon = (float(v) for v in pixel_to_latlon(gx, gy, 18, 2))
            crop = tiles.crop(lat, lon, size)
            gx0 = math.floor(gx - size / 2 + 0.5) - mosaic["px0"]
            gy0 = math.floor(gy - size / 2 + 0.5) - mosaic["py0"]
            assert (gx0 // 512 != (gx0 + size - 1) // 512) or (
                gy0 // 512 != (gy0 + size - 1) // 512
            )
            np.testing.assert_array_equal(crop.image, big[gy0 : gy0 + size, gx0 : gx0 + size])
            ref = pixel_to_latlon(
                gx0 + mosaic["px0"] + size / 2, gy0 + mosaic["py0"] + size / 2, 18, 2
            )
            assert crop.center_latlon == pytest.approx(tuple(float(r) for r in ref), abs=1e-12)


def test_lru_cache_decodes_each_tile_once(synth_root, synth_world):
    m = XyzTileMap(synth_root / "tiles", cache_tiles=256)
    lat, lon = _frames(synth_root)[0][3:]
    m.crop(lat, lon, 700)
    first = m.cache_info()
    assert first["hits"] == 0 and first["decodes"] == first["size"] >= 4
    for _ in range(3):
        m.crop(lat, lon, 700)
    again = m.cache_info()
    assert again["decodes"] == first["decodes"]
    assert again["hits"] == 3 * first["decodes"]
    small = XyzTileMap(synth_root / "tiles", cache_tiles=1)
    small.crop(lat, lon, 700)
    small.crop(lat, lon, 700)
    assert small.cache_info()["decodes"] == 2 * first["decodes"]
    assert small.cache_info()["size"] == 1


def test_coverage_error_says_point_size_and_coverage(tiles, synth_root):
    lat, lon = _frames(synth_root)[0][3:]
    assert tiles.covers(lat, lon, 512)
    far = (lat - 0.05, lon)
    assert not tiles.covers(*far, 512)
    with pytest.raises(SatelliteCoverageError) as err:
        tiles.crop(*far, 512)
    msg = str(err.value)
    assert isinstance(err.value, DataError)
    assert f"{far[0]:.7f}" in msg and "512 px" in msg
    assert "tiles at zoom 18" in msg and "lat 49.0" in msg
    # a crop far larger than the mosaic also leaves the coverage
    assert not tiles.covers(lat, lon, 6000)


def test_missing_tile_error_names_the_path(tmp_path, synth_root, synth_world):
    src = synth_root / "tiles"
    dst = tmp_path / "tiles"
    shutil.copytree(src, dst)
    lat, lon = _frames(synth_root)[0][3:]
    m = XyzTileMap(dst)
    gx0, gy0 = m.window_of(lat, lon, 512)
    tx, ty = gx0 // 512, gy0 // 512
    victim = dst / "18" / str(tx) / f"{ty}.png"
    victim.unlink()
    m = XyzTileMap(dst)
    with pytest.raises(SatelliteCoverageError, match=str(victim)):
        m.crop(lat, lon, 512)
    with pytest.raises(SatelliteCoverageError, match=str(victim)):
        m.tile(tx, ty)


def test_bad_tile_size_and_folders(tmp_path):
    (tmp_path / "18" / "100").mkdir(parents=True)
    bad = tmp_path / "18" / "100" / "200.png"
    cv2.imwrite(str(bad), np.zeros((256, 256, 3), np.uint8))
    m = XyzTileMap(tmp_path)
    with pytest.raises(DataError, match=r"200\.png: tile is 256 x 256 px, expected 512 x 512"):
        m.tile(100, 200)
    bad.write_bytes(b"not a png")
    m = XyzTileMap(tmp_path)
    with pytest.raises(DataError, match="not a readable image"):
        m.tile(100, 200)
    with pytest.raises(DataError, match="zoom 17 not found"):
        XyzTileMap(tmp_path, zoom=17)
    with pytest.raises(DataError, match="folder not found"):
        XyzTileMap(tmp_path / "nothing")


# --------------------------------------------------------------------------- patches
def test_patch_map_georeference_matches_export_and_tiles(synth_root, tiles):
    pm = PatchMap(synth_root)
    assert pm.centre == "grid"  # world.json documents the synthetic centre convention
    for date, drive, name, lat, lon in _frames(synth_root)[:3] + _frames(synth_root, "test2")[:2]:
        patch = pm.patch(date, drive, name, lat, lon)
        assert patch.image.shape == (1280, 1280, 3) and patch.c == (639.5, 639.5)
        # the GPS point lands where the exporter put it
        u, v = patch.latlon_to_uv(lat, lon)
        eu, ev = satmap_gps_uv(lat, lon, 18, 2)
        assert float(u) == pytest.approx(eu, abs=1e-6) and float(v) == pytest.approx(ev, abs=1e-6)
        # same pixels and georeference as the tiles' crop: world points land on the same pixel
        ref = tiles.crop(lat, lon, 1280)
        np.testing.assert_array_equal(patch.image, ref.image)
        assert patch.center_latlon == pytest.approx(ref.center_latlon, abs=1e-12)
        sub = pm.center_crop(patch, 512)
        ref512 = tiles.crop(lat, lon, 512)
        np.testing.assert_array_equal(sub.image, ref512.image)
        assert sub.center_latlon == pytest.approx(ref512.center_latlon, abs=1e-12)
        assert sub.c == (255.5, 255.5)


def test_patch_map_exact_centre_and_errors(tmp_path, synth_root):
    date, drive, name, lat, lon = _frames(synth_root)[0]
    exact = PatchMap(synth_root, centre="exact")
    p = exact.patch(date, drive, name, lat, lon)
    assert p.center_latlon == (lat, lon)
    u, v = p.latlon_to_uv(lat, lon)
    assert (float(u), float(v)) == pytest.approx((639.5, 639.5), abs=1e-9)
    # without world.json ('auto'), a plain KITTI-CVL folder means the exact-centre convention
    root = tmp_path / "cvl"
    (root / "satmap" / date / drive).mkdir(parents=True)
    shutil.copy(synth_root / "satmap" / date / drive / name, root / "satmap" / date / drive / name)
    assert PatchMap(root).centre == "exact"
    assert PatchMap(root / "satmap").centre == "exact"
    with pytest.raises(DataError, match=r"0000000099\.png: satellite patch .* not found"):
        PatchMap(root).patch(date, drive, "0000000099.png", lat, lon)
    small = root / "satmap" / date / drive / "0000000098.png"
    cv2.imwrite(str(small), np.zeros((640, 640, 3), np.uint8))
    with pytest.raises(DataError, match="expected 1280 x 1280"):
        PatchMap(root).patch(date, drive, "0000000098", lat, lon)
    with pytest.raises(DataError, match="satellite patch folder"):
        PatchMap(tmp_path / "none")


def test_center_crop_keeps_the_georeference(tiles, synth_root):
    lat, lon = _frames(synth_root)[1][3:]
    crop = tiles.crop(lat, lon, 600)
    probe_lat, probe_lon = crop.uv_to_latlon(123.0, 456.0)
    for size in (512, 301, 600):
        sub = center_crop(crop, size)
        x0 = math.floor(crop.c[0] - (size - 1) / 2 + 0.5)
        u, v = sub.latlon_to_uv(probe_lat, probe_lon)
        assert (float(u), float(v)) == pytest.approx((123.0 - x0, 456.0 - x0), abs=1e-6)
        np.testing.assert_array_equal(sub.image, crop.image[x0 : x0 + size, x0 : x0 + size])
    with pytest.raises(SatelliteCoverageError):
        center_crop(crop, 601)


# --------------------------------------------------------------------------- SIBCL grid tiles
def test_grid_tile_map_nearest_and_crops(sibcl_grid_root, synth_root, tiles):
    gm = GridTileMap(sibcl_grid_root)
    assert len(gm) >= 9
    gm2 = GridTileMap(sibcl_grid_root / "satmap_18")
    assert len(gm2) == len(gm)
    frames = _frames(synth_root) + _frames(synth_root, "test1") + _frames(synth_root, "test2")
    for _, _, _, lat, lon in frames:
        path, lat_c, lon_c = gm.nearest(lat, lon)
        assert path.is_file() and f"_lat_{lat_c!r}_long_{lon_c!r}_" in path.name
        # nearest by ground distance, brute force over all tiles in the frame's local metres
        gx, gy = latlon_to_pixel(lat, lon, 18, 2)
        d = [
            math.hypot(*(np.subtract(latlon_to_pixel(t.lat, t.lon, 18, 2), (gx, gy))))
            for t in gm.tiles
        ]
        assert gm.tiles[int(np.argmin(d))].path == path
        # the tile centre is the exact lat/lon of uv 639.5 in the tile: crops equal the tiles'
        crop = gm.crop(lat, lon, 512)
        ref = tiles.crop(lat, lon, 512)
        np.testing.assert_array_equal(crop.image, ref.image)
        assert crop.center_latlon == pytest.approx(ref.center_latlon, abs=1e-12)
        assert str(path) in crop.source
    assert gm.cache_info()["decodes"] <= len(gm)


def test_grid_tile_map_errors(tmp_path, sibcl_grid_root, synth_root):
    gm = GridTileMap(sibcl_grid_root)
    lat, lon = _frames(synth_root)[0][3:]
    path, _, _ = gm.nearest(lat, lon)
    assert gm.covers(lat, lon, 512) and not gm.covers(lat, lon, 1400)
    with pytest.raises(
        SatelliteCoverageError, match=f"does not fit in the nearest grid tile {path}"
    ):
        gm.crop(lat, lon, 1400)
    with pytest.raises(SatelliteCoverageError, match="does not fit"):
        gm.crop(lat + 0.01, lon, 512)  # 1.1 km north: nearest tile far away
    # bad names
    folder = tmp_path / "satmap_18"
    folder.mkdir()
    shutil.copy(path, folder / path.name)
    (folder / "satellite_3_lat_49.0_long_x_zoom_18.png").write_bytes(b"")
    with pytest.raises(DataError, match=r"long_x_zoom_18\.png: not a SIBCL grid tile name"):
        GridTileMap(tmp_path)
    (folder / "satellite_3_lat_49.0_long_x_zoom_18.png").unlink()
    wrong = folder / path.name.replace("_zoom_18_", "_zoom_17_")
    shutil.copy(path, wrong)
    with pytest.raises(DataError, match="expected zoom 18, scale 2"):
        GridTileMap(tmp_path)
    wrong.unlink()
    # a tile whose image does not have the size in its name
    small = folder / "satellite_9_lat_49.0_long_8.4_zoom_18_size_640x640_scale_2.png"
    cv2.imwrite(str(small), np.zeros((100, 100, 3), np.uint8))
    g = GridTileMap(tmp_path)
    with pytest.raises(DataError, match="expected 1280 x 1280"):
        g.image(g.tile_by_name(small.name))
    with pytest.raises(DataError, match="satmap_18"):
        GridTileMap(tmp_path / "none")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match="no grid tiles"):
        GridTileMap(empty)


def test_parse_grid_name():
    t = parse_grid_name("satellite_12_lat_42.29441_long_-83.223_zoom_18_size_640x640_scale_2.png")
    assert (t.index, t.lat, t.lon, t.zoom, t.scale, t.width_px) == (
        12,
        42.29441,
        -83.223,
        18,
        2,
        1280,
    )
    for bad in (
        "satellite_1_lat_49.0_long_8.4_zoom_18_size_640x640.png",
        "sat_1_lat_49.0_long_8.4_zoom_18_size_640x640_scale_2.png",
        "satellite_1_lat_99.0_long_8.4_zoom_18_size_640x640_scale_2.png",
    ):
        with pytest.raises(DataError, match="satellite_"):
            parse_grid_name(bad)


def test_sibcl_grid_from_a_mosaic(tmp_path, synth_root, synth_world, tiles):
    from sibcl_fg.synth.satellite_sim import SatMosaic
    from sibcl_fg.synth.sibcl_layout import write_sibcl_grid

    mosaic = _main_mosaic(synth_world)
    img = _stitched(synth_root, mosaic)
    h, w = img.shape[:2]
    zeros = np.zeros((h, w), np.uint8)
    sat = SatMosaic(img, zeros, zeros.astype(np.float32), mosaic["px0"], mosaic["py0"], 18, 2)
    grid = write_sibcl_grid(sat, tmp_path, stride_px=1280)
    assert len(grid.tiles) == 4 and grid.split_files == {}  # 2560 px: 2 x 2 tiles of 1280 px
    assert np.load(tmp_path / "raw_data" / "satellite_gps_center.npy").shape == (4, 3)
    gm = GridTileMap(tmp_path)
    for lat, lon in grid.centres_latlon:
        for dlat, dlon in ((0.0, 0.0), (0.0003, -0.0004)):  # ~(33 m, -29 m) off the centre
            crop = gm.crop(lat + dlat, lon + dlon, 512)
            ref = tiles.crop(lat + dlat, lon + dlon, 512)
            np.testing.assert_array_equal(crop.image, ref.image)
            assert crop.center_latlon == pytest.approx(ref.center_latlon, abs=1e-12)

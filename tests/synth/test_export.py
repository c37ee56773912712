"""Export of the synthetic world: KITTI layouts, plain readers, georeference, reproducibility."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from sibcl_fg.data.calib import KittiCalib, read_kitti_calib
from sibcl_fg.data.oxts import read_timestamps
from sibcl_fg.geometry.geodesy import LocalFrame, latlon_to_pixel, oxts_to_poses
from sibcl_fg.synth.export import (
    SATMAP_SIZE_PX,
    ExportOptions,
    decode_height_cm,
    export_town,
    kitti_timestamp,
    satmap_gps_uv,
    satmap_origin,
    town_date,
    write_world,
)
from sibcl_fg.synth.lidar_sim import LidarConfig
from sibcl_fg.synth.oxts_sim import KITTI_OXTS_DATAFORMAT
from sibcl_fg.synth.satellite_sim import SatelliteConfig, render_satellite
from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.tiny import StraightDrive, tiny_town
from sibcl_fg.synth.world import CLASSES

N_FRAMES = 3
STAMP_RE = re.compile(r"^\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}\.\d{9}$")
GROUND = {CLASSES[c] for c in ("road", "marking", "crosswalk", "sidewalk", "curb", "grass",
                               "parking", "field", "dirt")}  # fmt: skip


def small_calib() -> KittiCalib:
    """KITTI's calibration with the image shrunk 4x (same field of view)."""
    cal = KittiCalib()
    cal.P_rect_02 = cal.P_rect_02.copy()
    cal.P_rect_02[:2] /= 4.0
    cal.image_size = (310, 94)
    return cal


def make_world(out: Path, seed: int = 0) -> dict:
    town = tiny_town(seed=seed)
    c = town.config
    frame = LocalFrame(c.origin_lat, c.origin_lon, c.origin_alt)
    sat = render_satellite(town, frame, SatelliteConfig(seed=seed), np.random.default_rng(seed))
    drives = [
        StraightDrive(town, -15.0, -2.0, 0.0, 8.0, t0=3.0, n=N_FRAMES, name="east"),
        StraightDrive(town, -2.0, 25.0, -np.pi / 2, 6.0, t0=40.0, n=N_FRAMES, name="south"),
    ]
    calib = small_calib()
    opts = ExportOptions(lidar=LidarConfig(az_step_deg=0.6))
    date = town_date(c.style, c.seed)
    te = export_town(out, town, drives, frame, calib, sat, date, options=opts)
    doc = write_world(out, [te], {"test": True}, seed)
    return dict(town=town, frame=frame, sat=sat, drives=drives, calib=calib, date=date, te=te,
                doc=doc, out=out)  # fmt: skip


def tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("export_a"))


def drive_dir(w: dict, k: int) -> Path:
    return w["out"] / "raw_data" / w["date"] / w["te"].drives[k].folder


def test_kitti_raw_parses_with_plain_readers(world):
    w = world
    date_dir = w["out"] / "raw_data" / w["date"]
    cal = read_kitti_calib(date_dir)
    np.testing.assert_allclose(cal.T_imu2cam2, w["calib"].T_imu2cam2, atol=1e-6)
    assert cal.image_size == w["calib"].image_size
    for k, drive in enumerate(w["drives"]):
        d = drive_dir(w, k)
        oxts_files = sorted((d / "oxts" / "data").glob("*.txt"))
        assert [p.name for p in oxts_files] == [f"{i:010d}.txt" for i in range(N_FRAMES)]
        oxts = np.stack([np.loadtxt(p) for p in oxts_files])
        assert oxts.shape == (N_FRAMES, 30)
        assert (d / "oxts" / "dataformat.txt").read_text() == KITTI_OXTS_DATAFORMAT
        # OXTS -> pose recovers the true trajectory (the frame is given in world.json)
        lf = w["doc"]["towns"][0]["local_frame"]
        frame = LocalFrame(lf["lat0_deg"], lf["lon0_deg"], lf["alt0_m"])
        T = oxts_to_poses(oxts, frame)
        err = np.linalg.norm(T[:, :3, 3] - drive.T_imu2enu[:, :3, 3], axis=1)
        assert err.max() < 0.01
        for name in ("oxts/timestamps.txt", "image_02/timestamps.txt",
                     "velodyne_points/timestamps.txt", "velodyne_points/timestamps_start.txt",
                     "velodyne_points/timestamps_end.txt"):  # fmt: skip
            lines = (d / name).read_text().splitlines()
            assert len(lines) == N_FRAMES and all(STAMP_RE.match(s) for s in lines), name
        t = read_timestamps(d / "oxts" / "timestamps.txt")
        np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)
        t0 = read_timestamps(d / "velodyne_points" / "timestamps_start.txt")
        t1 = read_timestamps(d / "velodyne_points" / "timestamps_end.txt")
        np.testing.assert_allclose(t1 - t0, 0.1, atol=1e-6)
        assert np.all((t0 < t) & (t < t1))
        for i in range(N_FRAMES):
            b = d / "velodyne_points" / "data" / f"{i:010d}.bin"
            assert b.stat().st_size % 16 == 0 and b.stat().st_size > 16 * 5000
            pts = np.fromfile(b, dtype=np.float32).reshape(-1, 4)
            assert np.isfinite(pts).all() and (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all()
            img = cv2.imread(str(d / "image_02" / "data" / f"{i:010d}.png"), cv2.IMREAD_UNCHANGED)
            assert img.shape == (94, 310, 3) and img.dtype == np.uint8
        # gt poses: KITTI odometry lines of the camera pose
        gt = np.loadtxt(w["out"] / "gt_poses" / f"{w['te'].drives[k].folder}.txt")
        assert gt.shape == (N_FRAMES, 12)
        T_cam = drive.T_imu2enu @ w["calib"].T_cam2imu
        np.testing.assert_allclose(gt.reshape(-1, 3, 4), T_cam[:, :3], atol=1e-6)
    assert kitti_timestamp("2030_01_11", 12.3) == "2030-01-11 10:00:12.300000000"
    assert kitti_timestamp("2030_01_31", 14 * 3600 + 1e-9) == "2030-02-01 00:00:00.000000001"


def test_splits_world_json_and_tiles(world):
    w = world
    out = w["out"]
    train = (out / "train_files.txt").read_text().splitlines()
    val = (out / "val_files.txt").read_text().splitlines()
    test1 = (out / "test1_files.txt").read_text().splitlines()
    assert (out / "test2_files.txt").read_text() == ""
    f0, f1 = w["te"].drives[0].folder, w["te"].drives[1].folder
    assert train == [f"{w['date']}/{f0}/{i:010d}.png" for i in range(N_FRAMES)] and val == []
    assert len(test1) == N_FRAMES
    for line in test1:
        key, *nums = line.split(" ")
        # HighlyAccurate slices the key: day = [:10], drive dir = [:38], frame = [38:]
        assert key[:10] == w["date"] and key[11:37] == f1 and key[38:].endswith(".png")
        assert (out / "satmap" / key).is_file()
        assert len(nums) == 3 and all(-1 <= float(v) <= 1 for v in nums)
    doc = json.loads((out / "world.json").read_text())
    assert doc["classes"] == CLASSES and doc["truth_alt0_m"] == w["te"].truth_alt0_m
    assert doc["satellite"]["satmap_centre_uv"] == 639.5
    town = doc["towns"][0]
    assert town["date"] == w["date"] and [d["frames"] for d in town["drives"]] == [3, 3]
    assert town["tiles"] and all(
        (out / "tiles" / str(z) / str(x) / f"{y}.png").is_file() for z, x, y in town["tiles"]
    )
    z, x, y = town["tiles"][0]
    tile = cv2.imread(str(out / "tiles" / str(z) / str(x) / f"{y}.png"), cv2.IMREAD_UNCHANGED)
    hgt = cv2.imread(str(out / "truth" / str(z) / str(x) / f"{y}_height.png"), -1)
    cls = cv2.imread(str(out / "truth" / str(z) / str(x) / f"{y}_class.png"), -1)
    assert tile.shape == (512, 512, 3) and hgt.dtype == np.uint16 and cls.dtype == np.uint8


def read_tile_mosaic(out: Path, zoom: int, gx0: int, gy0: int, w: int, h: int, kind: str):
    """Assemble global pixels [gx0, gx0+w) x [gy0, gy0+h) from tiles ('image', 'class',
    'height'); missing tiles read as 0."""
    t = 512
    first = np.zeros((h, w, 3) if kind == "image" else (h, w), np.uint16)
    for ty in range(gy0 // t, (gy0 + h - 1) // t + 1):
        for tx in range(gx0 // t, (gx0 + w - 1) // t + 1):
            if kind == "image":
                p = out / "tiles" / str(zoom) / str(tx) / f"{ty}.png"
            else:
                p = out / "truth" / str(zoom) / str(tx) / f"{ty}_{kind}.png"
            if not p.is_file():
                continue
            a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if kind == "image":
                a = a[..., ::-1]
            r0, c0 = ty * t - gy0, tx * t - gx0
            rs, cs = slice(max(r0, 0), min(r0 + t, h)), slice(max(c0, 0), min(c0 + t, w))
            first[rs, cs] = a[rs.start - r0 : rs.stop - r0, cs.start - c0 : cs.stop - c0]
    return first


def test_truth_tiles_and_satmap_georeference(world):
    w = world
    out, frame, town = w["out"], w["frame"], w["town"]
    zoom, alt0 = 18, w["te"].truth_alt0_m
    # building 0 of the tiny town: footprint x in [20, 40], y in [23, 37], roof 12 m up
    lat, lon, _ = frame.to_latlon(np.array([[20.0, 37.0, 0.0], [40.0, 23.0, 0.0]]))
    px, py = latlon_to_pixel(lat, lon, zoom, 2)  # NW and SE corners, continuous pixels
    # a pixel belongs to the roof iff its centre (i + 0.5) is inside the footprint
    c_first, c_last = int(np.ceil(px[0] - 0.5)), int(np.ceil(px[1] - 0.5)) - 1
    r_first, r_last = int(np.ceil(py[0] - 0.5)), int(np.ceil(py[1] - 0.5)) - 1
    gx0, gy0 = c_first - 20, r_first - 20
    W, H = c_last - c_first + 41, r_last - r_first + 41
    cls = read_tile_mosaic(out, zoom, gx0, gy0, W, H, "class")
    rows, cols = np.nonzero(cls == CLASSES["building"])
    assert abs(rows.min() + gy0 - r_first) <= 1 and abs(rows.max() + gy0 - r_last) <= 1
    assert abs(cols.min() + gx0 - c_first) <= 1 and abs(cols.max() + gx0 - c_last) <= 1
    hgt = decode_height_cm(read_tile_mosaic(out, zoom, gx0, gy0, W, H, "height"), alt0)
    roof = town.buildings.base_z_m[0] + town.buildings.height_m[0] + frame.alt0
    inner = hgt[25:-25, 25:-25]
    assert np.nanmax(np.abs(inner - roof)) < 0.01
    # the satmap of a frame is the mosaic at the documented origin, and shows the roof there
    d = w["te"].drives[1]  # drives south past the building
    key = d.frame_keys[0]
    oxts = np.loadtxt(out / "raw_data" / w["date"] / d.folder / "oxts" / "data" / "0000000000.txt")
    sx0, sy0 = satmap_origin(oxts[0], oxts[1], zoom, 2)
    u, v = satmap_gps_uv(oxts[0], oxts[1], zoom, 2)
    assert abs(u - 639.5) <= 0.5 and abs(v - 639.5) <= 0.5
    gps_px = latlon_to_pixel(oxts[0], oxts[1], zoom, 2)
    np.testing.assert_allclose([u + sx0 + 0.5, v + sy0 + 0.5], gps_px, atol=1e-9)
    patch = cv2.imread(str(out / "satmap" / key))[..., ::-1]
    assert patch.shape == (SATMAP_SIZE_PX, SATMAP_SIZE_PX, 3)
    ref = read_tile_mosaic(out, zoom, sx0, sy0, SATMAP_SIZE_PX, SATMAP_SIZE_PX, "image")
    np.testing.assert_array_equal(patch, ref)
    # the roof edge in the image: the shift that best aligns the grey image with the truth
    # building mask is zero (+-1 px), so the image and the truth share the georeference
    box = (r_first - sy0, c_first - sx0, r_last - sy0 + 1, c_last - sx0 + 1)
    dy, dx = best_shift(patch, box)
    assert abs(dy) <= 1 and abs(dx) <= 1, (dy, dx)


def best_shift(image: np.ndarray, box: tuple[int, int, int, int], reach: int = 14):
    """(dy, dx) px that best aligns a rectangle mask (r0, c0, r1, c1) with the grey image."""
    r0, c0, r1, c1 = box
    grey = image.astype(np.float64).mean(-1)
    mask = np.zeros_like(grey)
    mask[r0:r1, c0:c1] = 1.0
    win = (slice(r0 - 30, r1 + 30), slice(c0 - 30, c1 + 30))
    scores = {}
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            m = np.roll(mask, (dy, dx), axis=(0, 1))[win].ravel()
            scores[(dy, dx)] = np.corrcoef(m, grey[win].ravel())[0, 1]
    return max(scores, key=scores.get)


def test_misregistration_moves_the_image_not_the_truth(world):
    town, frame = world["town"], world["frame"]
    cfg = SatelliteConfig(misregistration_m=(2.0, -1.0))  # 2 m east, 1 m south
    sat = render_satellite(town, frame, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(sat.class_id, world["sat"].class_id)
    np.testing.assert_array_equal(sat.alt_m, world["sat"].alt_m)
    lat, lon, _ = frame.to_latlon(np.array([[20.0, 37.0, 0.0], [40.0, 23.0, 0.0]]))
    px, py = latlon_to_pixel(lat, lon, 18, 2)
    c0, c1 = (int(np.ceil(v - 0.5)) - sat.px0 for v in px)
    r0, r1 = (int(np.ceil(v - 0.5)) - sat.py0 for v in py)
    gamma = frame.pixel_gamma(18, 2)
    dy, dx = best_shift(sat.image, (r0, c0, r1, c1))
    assert abs(dx - 2.0 / gamma) <= 1.5 and abs(dy - 1.0 / gamma) <= 1.5, (dy, dx)
    assert best_shift(world["sat"].image, (r0, c0, r1, c1)) in {
        (a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)
    }


def lidar_on_truth(w: dict, k: int, i: int, shift_enu=(0.0, 0.0)) -> tuple[float, float, int]:
    """(matching fraction, fraction above the top surface, n) of frame i of drive k."""
    out, drive, cal = w["out"], w["drives"][k], w["calib"]
    d = drive_dir(w, k)
    pts = np.fromfile(d / "velodyne_points" / "data" / f"{i:010d}.bin", np.float32).reshape(-1, 4)
    t0 = read_timestamps(d / "velodyne_points" / "timestamps_start.txt")[i]
    t1 = read_timestamps(d / "velodyne_points" / "timestamps_end.txt")[i]
    tm = read_timestamps(d / "oxts" / "timestamps.txt")[i]
    # KITTI / KISS-ICP per-point time from the azimuth, mapped to the drive's world clock
    frac = 0.5 * (-np.arctan2(pts[:, 1], pts[:, 0]) / np.pi + 1)
    times = drive.timestamps_s[i] + (t0 - tm) + frac * (t1 - t0)
    T = drive.pose_at(times) @ cal.T_velo2imu
    T[:, :2, 3] += np.asarray(shift_enu)
    xyz = np.einsum("nij,nj->ni", T[:, :3, :3], pts[:, :3].astype(np.float64)) + T[:, :3, 3]
    # what each point hit, from the scene (ray from the sensor at its time through the point)
    caster = SceneCaster(w["town"])
    origin = (drive.pose_at(times) @ cal.T_velo2imu)[:, :3, 3]
    true_xyz = xyz - np.r_[shift_enu, 0.0]
    dirs = true_xyz - origin
    rng_m = np.linalg.norm(dirs, axis=1)
    from sibcl_fg.synth.export import moving_cars_at

    dyn = moving_cars_at(w["town"], drive, drive.timestamps_s[i], 4.0)
    hits = caster.cast(origin, dirs, rng_m + 0.3, dyn)
    # keep the points whose surface is known (moving cars are re-posed during the sweep, so a
    # ray at the frame time may miss them) and static (moving cars are not in the truth)
    keep = ~hits.dynamic & (np.abs(hits.t - rng_m) < 0.15)
    assert keep.mean() > 0.97
    xyz, hit_cls = xyz[keep], hits.class_id[keep]
    # truth rasters from the tiles on disk
    lat, lon, _ = w["frame"].to_latlon(xyz)
    px, py = latlon_to_pixel(lat, lon, 18, 2)
    c, r = np.floor(px).astype(int), np.floor(py).astype(int)
    gx0, gy0 = c.min() - 2, r.min() - 2
    W, H = c.max() - gx0 + 3, r.max() - gy0 + 3
    cls = read_tile_mosaic(out, 18, gx0, gy0, W, H, "class")
    hgt = decode_height_cm(
        read_tile_mosaic(out, 18, gx0, gy0, W, H, "height"), w["te"].truth_alt0_m
    )
    rr, cc = r - gy0, c - gx0
    nb_cls = np.stack([cls[rr + a, cc + b] for a in (-1, 0, 1) for b in (-1, 0, 1)], 1)
    nb_hgt = np.stack([hgt[rr + a, cc + b] for a in (-1, 0, 1) for b in (-1, 0, 1)], 1)
    alt = xyz[:, 2] + w["frame"].alt0
    top = np.where(np.isnan(nb_hgt), -np.inf, nb_hgt).max(1)  # highest surface around
    same = (nb_cls == hit_cls[:, None]).any(1)
    # seen from above, a point under a canopy lies on "tree": that is its top-view class
    under_tree = (nb_cls == CLASSES["tree"]).any(1) & (alt < top - 0.3)
    match = same | under_tree
    above = alt > top + 0.05
    return float(match.mean()), float(above.mean()), int(len(xyz))


def test_lidar_points_fall_on_the_matching_truth_class(world):
    for k, i in ((0, 1), (1, 0)):
        match, above, n = lidar_on_truth(world, k, i)
        assert n > 5000
        assert match >= 0.95, (k, i, match)
        assert above == 0.0, (k, i, above)  # no point above the top surface (+ 5 cm)
        # with the pose shifted 3 m (sideways for each drive) the agreement drops clearly
        yaw = world["drives"][k].yaw
        shift = 3.0 * np.array([-np.sin(yaw), np.cos(yaw)])
        m_shift, above_shift, _ = lidar_on_truth(world, k, i, shift)
        assert m_shift < match - 0.1, (match, m_shift)
        assert above_shift > 0.05, above_shift


def test_same_arguments_same_bytes_other_seed_other_bytes(world, tmp_path):
    again = make_world(tmp_path / "b")
    assert tree_hash(again["out"]) == tree_hash(world["out"])
    other = make_world(tmp_path / "c", seed=1)
    assert tree_hash(other["out"]) != tree_hash(world["out"])


def test_splits_rule():
    from sibcl_fg.synth.export import DriveExport, TownExport, make_splits

    def town(role, date, n_drives, n_frames):
        drives = [
            DriveExport(f"{date}_drive_{k:04d}_sync", f"d{k}", k, n_frames, 0.0, 1.0, [0, 0, 1],
                        [f"{date}/{date}_drive_{k:04d}_sync/{i:010d}.png" for i in range(n_frames)])
            for k in range(1, n_drives + 1)
        ]  # fmt: skip
        return TownExport(role, date, "suburb", 0, LocalFrame(49.0, 8.4), {}, {}, [], 0.0, drives)

    s = make_splits([town("main", "2030_01_08", 3, 15), town("test", "2030_01_01", 2, 4)])
    assert len(s["train"]) + len(s["val"]) == 30 and len(s["val"]) == 3
    assert not set(s["train"]) & set(s["val"])
    assert s["val"][0] == "2030_01_08/2030_01_08_drive_0001_sync/0000000009.png"
    assert all("drive_0003" in k for k in s["test1"]) and len(s["test1"]) == 15
    assert all(k.startswith("2030_01_01/") for k in s["test2"]) and len(s["test2"]) == 8


def test_cli_synth_two_towns(tmp_path):
    from typer.testing import CliRunner

    from sibcl_fg.cli import app

    out = tmp_path / "synth"
    args = "synth --town suburb --seed 5 --drives 2 --frames 2 --size 80 --margin 20"
    args = args.split() + ["--test-town", "rural", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "world.json").read_text())
    main, test = doc["towns"]
    assert (main["role"], main["style"], main["seed"]) == ("main", "suburb", 5)
    assert (test["role"], test["style"], test["seed"]) == ("test", "rural", 1005)
    assert main["date"] == town_date("suburb", 5) != test["date"] == town_date("rural", 1005)
    assert test["local_frame"]["lon0_deg"] > main["local_frame"]["lon0_deg"]  # another area
    assert not {tuple(t) for t in main["tiles"]} & {tuple(t) for t in test["tiles"]}
    test2 = (out / "test2_files.txt").read_text().splitlines()
    assert len(test2) == 4 and all(line.startswith(test["date"] + "/") for line in test2)
    assert len((out / "train_files.txt").read_text().splitlines()) == 2
    for t in (main, test):
        for d in t["drives"]:
            ddir = out / "raw_data" / t["date"] / d["folder"]
            assert len(list((ddir / "velodyne_points" / "data").glob("*.bin"))) == 2
            img = cv2.imread(str(ddir / "image_02" / "data" / "0000000000.png"))
            assert img.shape == (375, 1242, 3)  # KITTI's image_02 by default

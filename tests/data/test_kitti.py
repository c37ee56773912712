"""KITTI raw / KITTI-CVL readers on the synthetic world: three satellite layouts, split offsets,
sequences and every kind of bad input (a broken copy of the world in tmp_path)."""

from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg.data.build import SampleConfig
from sibcl_fg.data.calib import read_kitti_calib
from sibcl_fg.data.kitti import (
    KittiCVLConfig,
    KittiCVLDataset,
    KittiRawDrive,
    KittiSequence,
    read_split_file,
)
from sibcl_fg.data.oxts import DataError, read_oxts_packet
from sibcl_fg.data.sample import Sample
from sibcl_fg.data.sampling import (
    InitPoseConfig,
    apply_offset,
    sample_init_offset,
    split_offsets_to_init,
)
from sibcl_fg.data.satmap import SatelliteCoverageError, XyzTileMap
from sibcl_fg.geometry.geodesy import LocalFrame, latlon_to_pixel
from sibcl_fg.geometry.satellite import body_to_sat_uv
from sibcl_fg.synth.export import decode_height_cm
from sibcl_fg.synth.world import CLASSES, GROUND_CLASSES

GROUND = np.array([CLASSES[c] for c in GROUND_CLASSES])
IMU_TO_ROAD_M = 0.93  # the IMU sits 0.93 m above the road (calib.IMU_HEIGHT_M)


# --------------------------------------------------------------------------- helpers
def split_lines(root: Path, name: str) -> list[str]:
    return [ln for ln in (root / f"{name}_files.txt").read_text().splitlines() if ln.strip()]


def key_parts(line: str) -> tuple[str, str, str]:
    date, drive, frame = line.split()[0].split("/")
    return date, drive, Path(frame).stem


def copy_world(src: Path, dst: Path, split: str = "test1", tiles: bool = False) -> Path:
    """A writable copy of the part of the world that `split` needs (to break it)."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src / "world.json", dst / "world.json")
    shutil.copy2(src / f"{split}_files.txt", dst / f"{split}_files.txt")
    drives = {key_parts(ln)[:2] for ln in split_lines(src, split)}
    for date, drive in drives:
        (dst / "raw_data" / date).mkdir(parents=True, exist_ok=True)
        for f in (src / "raw_data" / date).glob("calib_*.txt"):
            shutil.copy2(f, dst / "raw_data" / date / f.name)
        shutil.copytree(src / "raw_data" / date / drive, dst / "raw_data" / date / drive)
        shutil.copytree(src / "satmap" / date / drive, dst / "satmap" / date / drive)
    if tiles:
        shutil.copytree(src / "tiles", dst / "tiles")
    return dst


def truth_check(sample: Sample, world: Path, oxts_alt: float, pose=None) -> dict[str, float]:
    """How the sample's LiDAR points under `pose` (default truth) agree with the truth tiles.

    high_on_object: of the points > 1.5 m above the road, the fraction whose top-view pixel
    (3 x 3 neighbourhood) is an object class (building, tree, pole, car ...); low_on_ground:
    of the road-level points, the fraction over a ground class; above: the fraction of all
    points higher than every top surface around them + 0.3 m (impossible at the true pose).
    """
    alt0 = json.loads((world / "world.json").read_text())["truth_alt0_m"]
    pose = sample.pose_gt if pose is None else pose
    p = sample.points_level()[sample.points_mask].double()
    uv = body_to_sat_uv(p, pose.data.double(), sample.sat_proj.double()).numpy()
    lat, lon = sample.sat_center_latlon.tolist()
    rx, ry = latlon_to_pixel(lat, lon, 18, 2)
    g = uv - sample.sat_proj.c.double().numpy() + np.array([float(rx), float(ry)])
    col, row = np.floor(g[:, 0]).astype(int), np.floor(g[:, 1]).astype(int)
    gx0, gy0 = col.min() - 1, row.min() - 1
    W, H = col.max() - gx0 + 2, row.max() - gy0 + 2
    truth = world / "truth"
    cls = XyzTileMap(truth, 18, 2, suffix="_class.png", mode="raw").read_window(gx0, gy0, W, H)
    hgt = XyzTileMap(truth, 18, 2, suffix="_height.png", mode="raw").read_window(gx0, gy0, W, H)
    hgt = decode_height_cm(hgt, alt0)
    rr, cc = row - gy0, col - gx0
    nb = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]
    nb_cls = np.stack([cls[rr + a, cc + b] for a, b in nb], 1)
    nb_hgt = np.stack([hgt[rr + a, cc + b] for a, b in nb], 1)
    z = p[:, 2].numpy()
    high = z > -IMU_TO_ROAD_M + 1.5
    low = np.abs(z + IMU_TO_ROAD_M) < 0.3
    on_object = (~np.isin(nb_cls, GROUND) & (nb_cls != CLASSES["void"])).any(1)
    on_ground = np.isin(nb_cls, GROUND).any(1)
    top = np.where(np.isnan(nb_hgt), -np.inf, nb_hgt).max(1)
    return {
        "n_high": int(high.sum()),
        "high_on_object": float(on_object[high].mean()),
        "low_on_ground": float(on_ground[low].mean()),
        "above": float((oxts_alt + z > top + 0.3).mean()),
    }


def oxts_alt(ds: KittiCVLDataset, i: int) -> float:
    return float(read_oxts_packet(ds.frame_paths(ds.frames[i])["oxts"])[2])


# --------------------------------------------------------------------------- the three layouts
@pytest.mark.parametrize(
    "layout,split", [("patches", "test1"), ("tiles", "train"), ("grid", "test")]
)
def test_layouts_put_lidar_points_on_the_truth(layout, split, synth_root, sibcl_grid_root):
    root = sibcl_grid_root if layout == "grid" else synth_root
    ds = KittiCVLDataset(KittiCVLConfig(root=root, split=split, layout=layout))
    assert len(ds) == 5
    for i in (0, len(ds) - 1):
        s = ds[i]
        assert s.image.shape == (3, 375, 1242) and s.satellite.shape == (3, 512, 512)
        assert s.points_cam.shape == (5000, 3) and bool(s.points_mask.all())
        # the GPS point is within half a pixel of the crop centre
        assert float(s.pose_gt.xy.abs().max()) <= 0.5 * float(s.sat_proj.gamma) + 1e-6
        ids = s.ids
        date, drive, frame = key_parts(split_lines_of(ds)[i])
        assert (ids["dataset"], ids["date"], ids["drive"], ids["frame"]) == (
            "kitti", date, drive, frame,
        )  # fmt: skip
        assert ids["split_line"] == i + 1 and ids["split"] == ds.split_file.name
        r = truth_check(s, synth_root, oxts_alt(ds, i))
        assert r["n_high"] > 100
        assert r["high_on_object"] >= 0.98, r
        assert r["low_on_ground"] >= 0.95, r
        assert r["above"] <= 0.02, r
        # 3 m to the side the agreement drops clearly: the check has teeth
        off = truth_check(s, synth_root, oxts_alt(ds, i), apply_offset(s.pose_gt, 3.0, 0, 0))
        assert off["high_on_object"] < r["high_on_object"] - 0.1, (r, off)
        assert off["above"] > 3 * r["above"] + 0.02, (r, off)


def split_lines_of(ds: KittiCVLDataset) -> list[str]:
    return [ln for ln in ds.split_file.read_text().splitlines() if ln.strip()]


def test_layouts_agree_on_the_same_frame(synth_root, sibcl_grid_root):
    a = KittiCVLDataset(KittiCVLConfig(root=synth_root, split="test1", layout="patches"))[2]
    b = KittiCVLDataset(KittiCVLConfig(root=synth_root, split="test1", layout="tiles"))[2]
    c = KittiCVLDataset(KittiCVLConfig(root=sibcl_grid_root, split="test", layout="grid"))[2]
    for other in (b, c):
        torch.testing.assert_close(other.pose_gt.data, a.pose_gt.data, atol=1e-4, rtol=0)
        torch.testing.assert_close(other.sat_center_latlon, a.sat_center_latlon, atol=1e-9,
                                   rtol=0)  # fmt: skip
        torch.testing.assert_close(other.points_cam, a.points_cam)
        # the same ground seen in the crop (the patch, the tiles and the grid tile)
        assert (other.satellite - a.satellite).abs().mean() < 0.02


# --------------------------------------------------------------------------- priors
def test_split_offsets_are_honoured(synth_root):
    cfg = KittiCVLConfig(root=synth_root, split="test1", layout="patches")
    ds = KittiCVLDataset(cfg)
    lines = split_lines_of(ds)
    for i in (0, 3):
        s = ds[i]
        abc = [float(v) for v in lines[i].split()[1:]]
        expect = split_offsets_to_init(abc, (20.0, 20.0, 10.0))
        np.testing.assert_allclose(s.ids["init_offset"], expect)
        want = apply_offset(s.pose_gt.to(torch.float64), *expect)
        torch.testing.assert_close(s.pose_init.data.double(), want.data, atol=1e-4, rtol=0)
        # the prior is 20 |a| m along and 20 |b| m across the heading, turned by 10 c deg
        d = s.pose_gt.to(torch.float64).between(s.pose_init.to(torch.float64)).data
        np.testing.assert_allclose(d[0], -20 * abc[0], atol=1e-4)
        np.testing.assert_allclose(d[1], -20 * abc[1], atol=1e-4)
        np.testing.assert_allclose(d[2], -math.radians(10 * abc[2]), atol=1e-6)
    # without them the prior is drawn per frame from sample.init (and reproducibly)
    cfg2 = KittiCVLConfig(root=synth_root, split="test1", use_split_offsets=False)
    s2 = KittiCVLDataset(cfg2)[0]
    assert s2.ids["init_offset"] == sample_init_offset(s2.ids["key"], InitPoseConfig())
    assert s2.ids["init_offset"] != ds[0].ids["init_offset"]
    cfg3 = KittiCVLConfig(root=synth_root, split="test1", offset_scale=(10.0, 5.0, 2.0))
    s3 = KittiCVLDataset(cfg3)[0]
    abc = [float(v) for v in lines[0].split()[1:]]
    np.testing.assert_allclose(s3.ids["init_offset"], split_offsets_to_init(abc, (10, 5, 2)))


def test_sampled_priors_per_seed_and_epoch(synth_root):
    def ds(seed: int, **kw) -> KittiCVLDataset:
        sample = SampleConfig(n_points=500, init=InitPoseConfig(seed=seed))
        return KittiCVLDataset(KittiCVLConfig(root=synth_root, split="train", sample=sample, **kw))

    a, b, c = ds(0)[1], ds(0)[1], ds(1)[1]
    assert a.ids["init_offset"] == b.ids["init_offset"] != c.ids["init_offset"]
    torch.testing.assert_close(a.points_cam, b.points_cam)
    for s in (a, c):
        lat, lon, yaw = s.ids["init_offset"]
        assert abs(lat) <= 10 and abs(lon) <= 10 and abs(yaw) <= math.radians(30)
    v = ds(0, vary_per_epoch=True)
    first = v[1].ids["init_offset"]
    assert first == a.ids["init_offset"]  # epoch 0 = the fixed draw
    v.set_epoch(1)
    assert v[1].ids["init_offset"] != first


def test_native_and_resized_images(synth_root):
    sample = SampleConfig(image_size=(620, 188), n_points=1000, sat_size_px=256)
    s = KittiCVLDataset(KittiCVLConfig(root=synth_root, split="train", sample=sample))[0]
    assert s.image.shape == (3, 188, 620) and s.satellite.shape == (3, 256, 256)
    assert s.points_cam.shape == (1000, 3)
    K = read_kitti_calib(synth_root / "raw_data" / s.ids["date"]).K
    np.testing.assert_allclose(float(s.camera.f[0]), K[0, 0] * 620 / 1242, rtol=1e-5)
    uv, _ = s.camera.project(s.points_cam)
    assert bool(s.camera.in_image(uv).all())


# --------------------------------------------------------------------------- sequences
def test_sequence_in_time_order_with_point_times(synth_root):
    doc = json.loads((synth_root / "world.json").read_text())
    town = doc["towns"][0]
    lf = town["local_frame"]
    frame = LocalFrame(lf["lat0_deg"], lf["lon0_deg"], lf["alt0_m"])
    date, folder = town["date"], town["drives"][0]["folder"]
    seq = KittiSequence(synth_root, date, folder, frame=frame)
    frames = list(seq)
    assert len(frames) == len(seq) == 5 and seq.skipped == []
    stamps = [f.timestamp for f in frames]
    assert np.all(np.diff(stamps) > 0.05) and [f.index for f in frames] == list(range(5))
    calib = read_kitti_calib(synth_root / "raw_data" / date)
    gt = np.loadtxt(synth_root / "gt_poses" / f"{folder}.txt").reshape(-1, 3, 4)
    for f in frames:
        assert f.points.dtype == np.float32 and f.points.shape[1] == 4
        assert f.time_frac.shape == (len(f.points),)
        assert f.time_frac.min() >= 0.0 and f.time_frac.max() <= 1.0
        assert f.time_frac.max() - f.time_frac.min() > 0.9  # a full sweep
        assert f.oxts.shape == (30,)
        np.testing.assert_allclose((f.T_imu2enu @ calib.T_cam2imu)[:3], gt[f.index], atol=0.02)
        img = f.image
        assert img.dtype == np.uint8 and img.shape == (375, 1242, 3)
    # the default frame is the devkit's: the first packet at the origin
    seq0 = KittiSequence(synth_root, date, town["drives"][0]["number"], stop=2)
    first = next(iter(seq0))
    np.testing.assert_allclose(first.T_imu2enu[:3, 3], 0.0, atol=1e-6)
    assert len(seq0) == 2


def test_raw_drive_reader(synth_root):
    doc = json.loads((synth_root / "world.json").read_text())
    date = doc["towns"][0]["date"]
    for root in (synth_root, synth_root / "raw_data"):
        d = KittiRawDrive(root, date, 1)
        assert len(d) == 5 and d.has_oxts and d.frames[0] == "0000000000"
        assert d.image(0).shape == (375, 1242, 3)
        assert d.velodyne("0000000001").shape[1] == 4
        assert d.oxts(4).shape == (30,)
        for sensor in ("image_02", "velodyne", "oxts"):
            assert d.timestamps(sensor).shape == (5,)
        assert d.calib.image_size == (1242, 375)
        assert d.poses().shape == (5, 4, 4)


# --------------------------------------------------------------------------- bad input
def test_missing_folders_and_files(synth_root, tmp_path):
    w = copy_world(synth_root, tmp_path / "w")
    date, drive, frame = key_parts(split_lines(w, "test1")[0])
    with pytest.raises(DataError, match="KITTI-CVL root folder not found"):
        KittiCVLDataset(KittiCVLConfig(root=tmp_path / "nope"))
    with pytest.raises(DataError, match=r"split 'val2'.*not found.*val2_files\.txt"):
        KittiCVLDataset(KittiCVLConfig(root=w, split="val2"))
    with pytest.raises(DataError, match=r"2099_01_01.*date folder not found"):
        KittiRawDrive(w, "2099_01_01", 1)
    with pytest.raises(DataError, match=r"drive_0009_sync: KITTI raw drive folder not found"):
        KittiRawDrive(w, date, 9)
    with pytest.raises(DataError, match="XYZ tile folder of zoom 18 not found"):
        KittiCVLDataset(KittiCVLConfig(root=w, split="test1", layout="tiles"))
    with pytest.raises(DataError, match="satmap_18"):
        KittiCVLDataset(KittiCVLConfig(root=w, split="test1", layout="grid"))
    # a missing satellite patch is a frame not on disk
    (w / "satmap" / date / drive / f"{frame}.png").unlink()
    with pytest.raises(DataError, match=rf"test1_files\.txt:1: .*{frame}\.png not found"
                                        r" \(expected its satmap file\)"):  # fmt: skip
        KittiCVLDataset(KittiCVLConfig(root=w, split="test1"))
    # drive folders without their sensor folders
    shutil.rmtree(w / "raw_data" / date / drive / "image_02")
    shutil.rmtree(w / "raw_data" / date / drive / "velodyne_points")
    d = KittiRawDrive(w, date, drive)  # frames from oxts/data then
    assert len(d) == 5
    with pytest.raises(DataError, match=r"velodyne_points/data: velodyne folder not found"):
        d.velodyne(0)
    with pytest.raises(DataError, match=r"image_02/data/0000000000\.png: image not found"):
        d.image(0)
    shutil.rmtree(w / "raw_data" / date / drive / "oxts")
    with pytest.raises(DataError, match=r"image_02/data: image_02 data folder not found"):
        KittiRawDrive(w, date, drive)


def test_split_frame_not_on_disk(synth_root, tmp_path):
    w = copy_world(synth_root, tmp_path / "w")
    lines = split_lines(w, "test1")
    date, drive, frame = key_parts(lines[2])
    (w / "raw_data" / date / drive / "velodyne_points" / "data" / f"{frame}.bin").unlink()
    with pytest.raises(DataError) as err:
        KittiCVLDataset(KittiCVLConfig(root=w, split="test1"))
    msg = str(err.value)
    assert "test1_files.txt:3" in msg and f"{date}/{drive}/{frame}.png" in msg
    assert f"velodyne_points/data/{frame}.bin not found" in msg and "velodyne file" in msg
    # an extra line naming a frame that was never recorded
    (w / "mine_files.txt").write_text(lines[0] + "\n" + f"{date}/{drive}/0000000099.png\n")
    with pytest.raises(DataError, match=r"mine_files\.txt:2: frame .*0000000099\.png is not"):
        KittiCVLDataset(KittiCVLConfig(root=w, split=str(w / "mine_files.txt")))
    # malformed split lines name the line too
    for bad in (
        "just-a-word",
        f"{date}/{drive}/{frame}.png 0.1 0.2",
        f"{date}/{drive}/x.png a b c",
    ):
        (w / "bad_files.txt").write_text(lines[0] + "\n\n" + bad + "\n")
        with pytest.raises(DataError, match=r"bad_files\.txt:3: expected '<date>/<drive>/"):
            read_split_file(w / "bad_files.txt")


def test_malformed_calibration_and_oxts(synth_root, tmp_path):
    w = copy_world(synth_root, tmp_path / "w")
    date, drive, frame = key_parts(split_lines(w, "test1")[1])
    oxts = w / "raw_data" / date / drive / "oxts" / "data" / f"{frame}.txt"
    good = oxts.read_text().split()
    oxts.write_text(" ".join(good[:29]) + "\n")  # a field short
    ds = KittiCVLDataset(KittiCVLConfig(root=w, split="test1"))
    with pytest.raises(DataError, match=rf"{frame}\.txt: expected 30 numbers, got 29"):
        ds[1]
    oxts.write_text(" ".join(["nan"] + good[1:]) + "\n")
    with pytest.raises(DataError, match=rf"{frame}\.txt: non-finite lat/lon"):
        ds[1]
    ds[0]  # the other frames still load
    calib = w / "raw_data" / date / "calib_cam_to_cam.txt"
    lines = calib.read_text().splitlines()
    calib.write_text("\n".join("P_rect_02: 1.0 2.0" if ln.startswith("P_rect_02:") else ln
                               for ln in lines) + "\n")  # fmt: skip
    with pytest.raises(DataError, match=r"calib_cam_to_cam\.txt: key 'P_rect_02' must have 12"):
        KittiCVLDataset(KittiCVLConfig(root=w, split="test1"))


def test_velodyne_size_not_a_multiple_of_16(synth_root, tmp_path):
    w = copy_world(synth_root, tmp_path / "w")
    date, drive, frame = key_parts(split_lines(w, "test1")[0])
    path = w / "raw_data" / date / drive / "velodyne_points" / "data" / f"{frame}.bin"
    data = path.read_bytes()
    path.write_bytes(data[:-6])
    ds = KittiCVLDataset(KittiCVLConfig(root=w, split="test1"))
    with pytest.raises(DataError, match=rf"{frame}\.bin: velodyne scan of {len(data) - 6} bytes "
                                        "is not a multiple of 16"):  # fmt: skip
        ds[0]
    with pytest.raises(DataError, match="float32 x, y, z, reflectance"):
        KittiRawDrive(w, date, drive).velodyne(0)


def test_missing_tile_and_gps_outside_coverage(synth_root, sibcl_grid_root, tmp_path):
    w = copy_world(synth_root, tmp_path / "w", tiles=True)
    ds = KittiCVLDataset(KittiCVLConfig(root=w, split="test1", layout="tiles"))
    ds[0]
    # remove a tile the first frame needs
    tiles = XyzTileMap(w / "tiles", 18, 2)
    f = ds.frames[0]
    lat, lon = (float(v) for v in read_oxts_packet(ds.frame_paths(f)["oxts"])[:2])
    gx0, gy0 = tiles.window_of(lat, lon, 512)
    x, y = gx0 // 512, gy0 // 512
    tile = w / "tiles" / "18" / str(x) / f"{y}.png"
    assert tile.is_file()
    tile.unlink()
    ds = KittiCVLDataset(KittiCVLConfig(root=w, split="test1", layout="tiles"))
    with pytest.raises(SatelliteCoverageError, match=rf"leaves the coverage: missing tile\(s\) "
                                                     rf".*18/{x}/{y}\.png"):  # fmt: skip
        ds[0]
    # a GPS position far from the mapped area: tiles and grid both say so
    date, drive = f.date, f.drive
    oxts = w / "raw_data" / date / drive / "oxts" / "data" / "0000000001.txt"
    vals = oxts.read_text().split()
    vals[0], vals[1] = "48.5", "9.5"
    oxts.write_text(" ".join(vals) + "\n")
    with pytest.raises(SatelliteCoverageError, match=r"\(48\.5000000, 9\.5000000\) leaves"):
        ds[1]
    g = tmp_path / "g"
    shutil.copytree(sibcl_grid_root / "satmap_18", g / "satmap_18")
    (g / "kitti_split").mkdir()
    (g / "kitti_split" / "test_files.txt").write_text(split_lines(w, "test1")[1].split()[0])
    (g / "raw_data").symlink_to(w / "raw_data")
    gds = KittiCVLDataset(KittiCVLConfig(root=g, split="test", layout="grid"))
    with pytest.raises(SatelliteCoverageError, match=r"does not fit in the nearest grid tile"):
        gds[0]


def test_sequence_skips_broken_frames_with_a_warning(synth_root, tmp_path, caplog):
    w = copy_world(synth_root, tmp_path / "w")
    date, drive, _ = key_parts(split_lines(w, "test1")[0])
    d = w / "raw_data" / date / drive
    (d / "image_02" / "data" / "0000000001.png").write_bytes(b"not a png at all" * 4)
    bin2 = d / "velodyne_points" / "data" / "0000000002.bin"
    bin2.write_bytes(bin2.read_bytes()[:-3])
    ox3 = d / "oxts" / "data" / "0000000003.txt"
    ox3.write_text(ox3.read_text().replace(" ", " x", 1))
    with caplog.at_level(logging.WARNING, logger="sibcl_fg.data.kitti"):
        seq = KittiSequence(w, date, drive)
        frames = list(seq)
    assert [f.index for f in frames] == [0, 4]
    assert [i for i, _ in seq.skipped] == [1, 2, 3]
    reasons = dict(seq.skipped)
    assert "0000000001.png: not a PNG image" in reasons[1]
    assert "0000000002.bin" in reasons[2] and "multiple of 16" in reasons[2]
    assert "0000000003.txt: expected 30 numbers" in reasons[3]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 3 and all("skipping frame" in m for m in warned)
    # the remaining poses are the true ones (not shifted by the broken frames)
    ref = list(KittiSequence(synth_root, date, drive, frame=seq.frame))
    np.testing.assert_allclose(frames[1].T_imu2enu, ref[4].T_imu2enu)
    # the first packet broken: the default frame comes from the first readable packet
    ox0 = d / "oxts" / "data" / "0000000000.txt"
    ox0.write_text("garbage\n")
    seq2 = KittiSequence(w, date, drive)
    only = list(seq2)
    assert [f.index for f in only] == [4] and len(seq2.skipped) == 4
    # (frame 1's packet is fine, only its image is broken)
    assert seq2.frame is not None
    assert seq2.frame.lat0 == float(read_oxts_packet(d / "oxts" / "data" / "0000000001.txt")[0])
    T_ref = ref[4].T_imu2enu[:3, 3] - ref[1].T_imu2enu[:3, 3]
    np.testing.assert_allclose(only[0].T_imu2enu[:3, 3], T_ref, atol=0.01)
    # a decode check catches images whose header is fine but whose data is not
    img4 = d / "image_02" / "data" / "0000000004.png"
    img4.write_bytes(img4.read_bytes()[:200])
    assert [f.index for f in KittiSequence(w, date, drive, verify_images="header")] == [4]
    seq3 = KittiSequence(w, date, drive, verify_images="decode")
    assert list(seq3) == [] and len(seq3.skipped) == 5


# --------------------------------------------------------------------------- crop jitter
def test_crop_jitter_moves_the_crop_not_the_georeference(synth_root):
    """With sample.crop_jitter_m the crop centre is drawn around the GPS point (per frame and
    epoch, the same in every layout); the true pose then sits off-centre by the draw, and
    the LiDAR points still land on the truth."""

    def ds(layout: str, jitter: float, **kw) -> KittiCVLDataset:
        sample = SampleConfig(n_points=2000, crop_jitter_m=jitter)
        return KittiCVLDataset(KittiCVLConfig(root=synth_root, split="test1", layout=layout,
                                              sample=sample, **kw))  # fmt: skip

    centred = ds("patches", 0.0)[1]
    a, b = ds("patches", 10.0)[1], ds("tiles", 10.0)[1]
    off = a.pose_gt.xy.double()
    assert float(off.abs().max()) <= 10.0 + float(a.sat_proj.gamma)
    assert float(off.norm()) > 1.0  # moved (a draw within 1 m has probability ~1 %)
    torch.testing.assert_close(b.pose_gt.data, a.pose_gt.data, atol=1e-4, rtol=0)
    assert (b.satellite - a.satellite).abs().mean() < 0.02
    # the frame's true GPS position is the same point of the world: the two crops' local
    # frames differ by the jitter
    la, lo, _ = LocalFrame(*a.sat_center_latlon.tolist()).to_latlon(off.numpy())
    lc, oc, _ = LocalFrame(*centred.sat_center_latlon.tolist()).to_latlon(
        centred.pose_gt.xy.double().numpy()
    )
    assert abs(float(la) - float(lc)) < 1e-7 and abs(float(lo) - float(oc)) < 1e-7
    r = truth_check(a, synth_root, oxts_alt(ds("patches", 10.0), 1))
    assert r["high_on_object"] >= 0.98 and r["low_on_ground"] >= 0.95, r
    # reproducible per frame, redrawn per epoch
    assert torch.equal(ds("patches", 10.0)[1].pose_gt.data, a.pose_gt.data)
    v = ds("patches", 10.0, vary_per_epoch=True)
    v.set_epoch(1)
    assert not torch.allclose(v[1].pose_gt.data, a.pose_gt.data)
    with pytest.raises(Exception, match="crop_jitter_m"):
        SampleConfig(crop_jitter_m=-1.0)

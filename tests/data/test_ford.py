"""FordAV-CVL loader on a synthetic Ford log (SIBCL's layout), its truth and its bad inputs."""

from __future__ import annotations

import hashlib
import math
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from sibcl_fg.data.augment import AugmentConfig
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.data.ford import (
    FORD_IMAGE_SIZE,
    FordCVLConfig,
    FordCVLDataset,
    lzf_decompress,
    ned_to_oxts,
    read_pcd,
    read_pcd_xyz,
)
from sibcl_fg.data.oxts import DataError
from sibcl_fg.data.satmap import SatelliteCoverageError
from sibcl_fg.geometry.geodesy import latlon_to_pixel, meters_per_pixel
from sibcl_fg.geometry.pose import euler_zyx_to_R
from sibcl_fg.geometry.satellite import body_to_sat_uv
from sibcl_fg.synth.ford_layout import (
    FordFixtureOptions,
    ford_frame,
    pcd_bytes,
    write_ford_fixture,
)
from sibcl_fg.synth.satellite_sim import SatelliteConfig, render_satellite
from sibcl_fg.synth.scene import SceneCaster
from sibcl_fg.synth.tiny import StraightDrive, tiny_town
from sibcl_fg.synth.world import CLASSES, GROUND_CLASSES

N_FRAMES = 4
LOG = "2017-10-26-V2-Log4"
SAT_PX = 512
ROADLIKE = {CLASSES[c] for c in ("road", "marking", "crosswalk")}
GROUND = {CLASSES[c] for c in GROUND_CLASSES}


def tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def world():
    town = tiny_town(seed=0)
    frame = ford_frame()
    caster = SceneCaster(town)
    sat = render_satellite(town, frame, SatelliteConfig(seed=0), np.random.default_rng(0), caster)
    drive = StraightDrive(town, -12.0, -2.0, 0.06, 8.0, t0=3.0, n=N_FRAMES)
    return dict(town=town, frame=frame, caster=caster, sat=sat, drive=drive)


@pytest.fixture(scope="module")
def fx(world, tmp_path_factory):
    w = world
    out = tmp_path_factory.mktemp("ford")
    return write_ford_fixture(out, w["town"], w["drive"], w["frame"], w["sat"],
                              n_frames=N_FRAMES, caster=w["caster"])  # fmt: skip


def make_cfg(root: Path, **kw) -> FordCVLConfig:
    sample = kw.pop("sample", SampleConfig(sat_size_px=SAT_PX, n_points=2000))
    return FordCVLConfig(root=str(root), split="test", sample=sample, **kw)


@pytest.fixture(scope="module")
def ds(fx):
    return FordCVLDataset(make_cfg(fx.root))


@pytest.fixture
def broken(fx, tmp_path):
    """A fresh copy of the fixture to break."""
    dst = tmp_path / "ford"
    shutil.copytree(fx.root, dst)
    return dst


# --------------------------------------------------------------------------- the layout
def test_layout_is_sibcls(fx):
    root, log = fx.root, fx.root / LOG
    intr = yaml.safe_load((root / "V2" / "cameraFrontLeftIntrinsics.yaml").read_text())
    assert len(intr["K"]) == 9 and (intr["width"], intr["height"]) == fx.image_size
    assert fx.image_size == (round(FORD_IMAGE_SIZE[0] / 4), round(FORD_IMAGE_SIZE[1] / 4))
    extr = yaml.safe_load((root / "V2" / "cameraFrontLeft_body.yaml").read_text())
    assert set(extr["transform"]["rotation"]) == set("wxyz")
    assert set(extr["transform"]["translation"]) == set("xyz")
    # SIBCL: file_name = readlines(); pop(0); image = <log>-FL/name[:-1]; pcd = name[:-5].pcd
    lines = (log / "info_files" / f"{LOG}-FL-names.txt").read_text().splitlines(True)
    lines.pop(0)
    assert [s[:-1] for s in lines] == fx.names and len(lines) == N_FRAMES
    for s in lines:
        img = cv2.imread(str(log / f"{LOG}-FL" / s[:-1]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (fx.image_size[1], fx.image_size[0], 3)
        assert (log / "pcd" / (s[:-5] + ".pcd")).is_file()
        assert len(s[:-5]) == 16 and s[:-5].isdigit()  # microseconds since the epoch
    info = log / "info_files"
    n = N_FRAMES
    shapes = {"groundview_gps.npy": (n, 3), "groundview_yaws_pose_gt.npy": (n,),
              "groundview_pitchs_pose_gt.npy": (n,), "groundview_rolls_pose_gt.npy": (n,),
              "groundview_satellite_pair.npy": (n,),
              "satellite_gps_center.npy": (len(fx.sat_names), 3)}  # fmt: skip
    for name, shape in shapes.items():
        assert np.load(info / name, allow_pickle=True).shape == shape, name
    # SIBCL: satellite index = name.split("_")[1], lat = [3], lon = [5]; mpp at that lat
    pair = np.load(info / "groundview_satellite_pair.npy")
    sats = {int(p.name.split("_")[1]): p for p in (log / "Satellite_Images_18").glob("*.png")}
    assert set(pair.tolist()) <= set(sats) and len(sats) == len(fx.sat_names)
    for k, p in sats.items():
        parts = p.name.split("_")
        lat, lon = float(parts[3]), float(parts[5])
        np.testing.assert_allclose([lat, lon], fx.sat_centers[k, :2], rtol=0, atol=1e-12)
        mpp = 156543.03392 * np.cos(lat * np.pi / 180.0) / np.power(2, 18) / 2.0
        assert abs(mpp - 0.2208) < 5e-4
        assert cv2.imread(str(p)).shape == (1280, 1280, 3)
    assert 41.0 < fx.gps[:, 0].min() and fx.gps[:, 0].max() < 43.0  # Ford-like coordinates


def test_ned_attitude_matches_the_truth(fx):
    """The written NED angles, composed as matrices, give the true FLU attitude."""
    M = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # ENU <-> NED (its own inverse)
    F = np.diag([1.0, -1, -1])  # FRD <-> FLU
    for i in range(N_FRAMES):
        r, p, h = np.radians(fx.rpy_ned_deg[i])
        R_ned_frd = np.asarray(euler_zyx_to_R(r, p, h))
        np.testing.assert_allclose(M @ R_ned_frd @ F, fx.T_imu2enu[i, :3, :3], atol=1e-9)
        rr, pp, yy = ned_to_oxts(*fx.rpy_ned_deg[i])
        np.testing.assert_allclose(np.asarray(euler_zyx_to_R(rr, pp, yy)),
                                   fx.T_imu2enu[i, :3, :3], atol=1e-9)  # fmt: skip


# --------------------------------------------------------------------------- samples vs truth
def test_samples_carry_the_true_pose(ds, fx):
    assert len(ds) == N_FRAMES and ds.names == fx.names
    for idx in range(len(ds)):
        s = ds[idx]
        assert s.image.shape == (3, fx.image_size[1], fx.image_size[0])
        assert s.satellite.shape == (3, SAT_PX, SAT_PX)
        assert abs(float(s.sat_proj.gamma) - float(meters_per_pixel(fx.gps[idx, 0]))) < 1e-4
        # the truth in the sample's local frame: GPS lat/lon relative to the crop centre
        lat_c, lon_c = s.sat_center_latlon.tolist()
        gx, gy = latlon_to_pixel(fx.gps[idx, 0], fx.gps[idx, 1], 18, 2)
        cx, cy = latlon_to_pixel(lat_c, lon_c, 18, 2)
        g = float(s.sat_proj.gamma)
        np.testing.assert_allclose(s.pose_gt.xy.numpy(), [(gx - cx) * g, (cy - gy) * g],
                                   atol=0.01)  # fmt: skip
        assert abs(float(s.pose_gt.xy.norm())) < 0.2  # the crop is centred on the GPS
        # the camera attitude is the fixture's
        R_true = fx.T_imu2enu[idx, :3, :3] @ fx.T_cam2imu[:3, :3]
        R = s.T_cam2enu().R.double().numpy()
        assert np.abs(R - R_true).max() < 1e-5
        np.testing.assert_allclose(s.T_cam2imu.to_4x4().double().numpy(), fx.T_cam2imu,
                                   atol=1e-6)  # fmt: skip
        np.testing.assert_allclose(s.camera.K.double().numpy(), fx.K, atol=1e-5)
        assert float(s.timestamp) == pytest.approx(int(fx.names[idx][:-4]) * 1e-6, abs=1e-6)
        # the prior: paper box (+-10 m, +-10 m, +-30 deg) in the truth's axes
        d_lat, d_lon, d_yaw = s.ids["init_offset"]
        assert abs(d_lat) <= 10 and abs(d_lon) <= 10 and abs(d_yaw) <= math.radians(30)
        assert s.ids["key"] == f"{LOG}/{fx.names[idx]}" and s.ids["dataset"] == "ford"


def _sat_classes(s, p_cam: np.ndarray, sat, dilate: int = 0) -> np.ndarray:
    """Truth classes (sets, as an (N, k) array) around the satellite pixels of camera points
    under the sample's true pose; ``dilate`` px of neighbourhood."""
    p = torch.as_tensor(p_cam, dtype=torch.float64)
    p_imu = p @ s.T_cam2imu.R.double().T + s.T_cam2imu.t.double()
    p_level = p_imu @ s.R_imu2level.double().T
    uv = body_to_sat_uv(p_level, s.pose_gt.data.double(), s.sat_proj.double()).numpy()
    cx, cy = latlon_to_pixel(*s.sat_center_latlon.tolist(), 18, 2)
    cu, cv_ = s.sat_proj.c.double().tolist()
    # uv (pixel centres at integers) -> global continuous px = uv - c + g_ref; pixel = floor
    gx = np.floor(uv[:, 0] - cu + float(cx)).astype(np.int64)
    gy = np.floor(uv[:, 1] - cv_ + float(cy)).astype(np.int64)
    out = []
    for dy in range(-dilate, dilate + 1):
        for dx in range(-dilate, dilate + 1):
            r = np.clip(gy + dy - sat.py0, 0, sat.shape[0] - 1)
            c = np.clip(gx + dx - sat.px0, 0, sat.shape[1] - 1)
            out.append(sat.class_id[r, c])
    return np.stack(out, -1)


def test_points_land_on_their_class_in_the_satellite_truth(ds, fx, world):
    sat = world["sat"]
    for idx in range(len(ds)):
        s = ds[idx]
        f = read_pcd(fx.log_dir / "pcd" / (fx.names[idx][:-4] + ".pcd"))
        xyz = np.stack([f["x"], f["y"], f["z"]], -1).astype(np.float64)
        label = f["label"]
        assert len(xyz) == fx.n_points[idx] > 5000
        bld = label == CLASSES["building"]
        road = np.isin(label, list(ROADLIKE))
        assert bld.sum() > 200 and road.sum() > 1000
        # building walls lie on the footprint edge: within one satellite pixel of a building
        cls = _sat_classes(s, xyz[bld], sat, dilate=1)
        assert (cls == CLASSES["building"]).any(1).mean() >= 0.9
        # road surface points: on road / marking / crosswalk pixels, exactly
        cls = _sat_classes(s, xyz[road], sat)[:, 0]
        assert np.isin(cls, list(ROADLIKE)).mean() >= 0.9
        # all ground points on ground pixels (trees' canopies hide some from above)
        gnd = np.isin(label, list(GROUND))
        cls = _sat_classes(s, xyz[gnd], sat)[:, 0]
        assert np.isin(cls, list(GROUND)).mean() >= 0.9
        # the sample's points are map points of the frame
        pts = np.ascontiguousarray(s.points_cam[s.points_mask].numpy(), np.float32)
        rows = np.ascontiguousarray(xyz.astype(np.float32))
        as_bytes = {r.tobytes() for r in rows}
        assert all(p.tobytes() in as_bytes for p in pts)  # exactly, T_velo2cam = I
        assert s.ids["n_valid_points"] > 0.8 * len(xyz)


def test_points_project_into_the_image_at_their_depth(ds, fx, world):
    caster = world["caster"]
    for idx in range(len(ds)):
        s = ds[idx]
        pts = s.points_cam[s.points_mask].double()
        assert len(pts) == 2000
        uv, visible = s.camera.to(torch.float64).project(pts)
        w, h = fx.image_size
        assert bool(visible.all())
        assert (uv[:, 0] >= -0.5).all() and (uv[:, 0] <= w - 0.5).all()
        assert (uv[:, 1] >= -0.5).all() and (uv[:, 1] <= h - 0.5).all()
        z = pts[:, 2].numpy()
        assert z.min() >= 0.5 and z.max() <= 50.0
        # a ray from the true camera to each point first hits the world at that point
        T = fx.T_imu2enu[idx] @ fx.T_cam2imu
        p_enu = pts.numpy() @ T[:3, :3].T + T[:3, 3]
        o = T[:3, 3]
        rng = np.linalg.norm(p_enu - o, axis=1)
        hits = caster.cast(o[None], p_enu - o, max_range=200.0)
        err = hits.t - rng
        # map points carry 1 cm noise: at grazing incidence a point just under the surface is
        # met early along its ray but lies 1 cm off the plane of the surface that was hit
        off_plane = np.abs(np.einsum("ij,ij->i", p_enu - hits.xyz, hits.normal))
        on_hit = (np.abs(err) < 0.2 + 0.01 * rng) | (off_plane < 0.05)
        assert (on_hit | (err > 0)).mean() > 0.995  # nothing hides the point from the camera
        assert on_hit.mean() > 0.98  # and the ray meets the world at the point


def test_determinism_and_selection(fx, world, tmp_path):
    a = FordCVLDataset(make_cfg(fx.root))[2]
    b = FordCVLDataset(make_cfg(fx.root))[2]
    assert torch.equal(a.points_cam, b.points_cam) and torch.equal(a.image, b.image)
    assert torch.equal(a.pose_init.data, b.pose_init.data) and torch.equal(a.satellite, b.satellite)
    # a different seed moves the prior
    cfg = make_cfg(fx.root)
    cfg.sample = replace(cfg.sample, init=replace(cfg.sample.init, seed=5))
    c = FordCVLDataset(cfg)[2]
    assert not torch.equal(a.pose_init.data, c.pose_init.data)
    sub = FordCVLDataset(make_cfg(fx.root, frame_start=1, frame_step=2))
    assert sub.names == fx.names[1::2]
    assert torch.equal(sub[0].points_cam, FordCVLDataset(make_cfg(fx.root))[1].points_cam)
    # the fixture writer: same inputs, same bytes
    w = world
    again = write_ford_fixture(tmp_path / "again", w["town"], w["drive"], w["frame"], w["sat"],
                               n_frames=N_FRAMES, caster=w["caster"])  # fmt: skip
    assert tree_hash(again.root) == tree_hash(fx.root)


def test_tile_centred_crops_augmentation_and_registry(fx):
    from sibcl_fg.data.registry import DATASETS, make_dataset, make_loader

    assert DATASETS["ford"] is FordCVLDataset
    ds = make_dataset("ford", {"root": str(fx.root), "sat_center": "tile",
                               "sample": {"sat_size_px": 1280, "n_points": 500}})  # fmt: skip
    s = ds[0]
    tile = fx.sat_centers[fx.pair[0]]
    np.testing.assert_allclose(s.sat_center_latlon.numpy(), tile[:2], atol=1e-9)
    assert s.satellite.shape == (3, 1280, 1280) and s.ids["n_valid_points"] > 0
    batch = next(iter(make_loader(ds, batch_size=2)))
    assert batch.points_cam.shape == (2, 500, 3)
    aug = FordCVLDataset(make_cfg(fx.root, augment=AugmentConfig(seed=1)))
    s1, s2 = aug[1], aug[1]
    assert torch.equal(s1.image, s2.image) and "sat_rotation_rad" in s1.ids
    aug.set_epoch(1)
    assert not torch.equal(aug[1].image, s1.image)


def test_sibcl_default_intrinsics_size(broken):
    """Without width/height in the yaml, K is for Ford's 1656 x 860 and is scaled down."""
    p = broken / "V2" / "cameraFrontLeftIntrinsics.yaml"
    doc = yaml.safe_load(p.read_text())
    K = np.asarray(doc["K"]).reshape(3, 3)
    K[:2] *= 4.0
    doc["K"] = [float(v) for v in K.ravel()]
    del doc["width"], doc["height"]
    p.write_text(yaml.safe_dump(doc))
    ds = FordCVLDataset(make_cfg(broken))
    np.testing.assert_allclose(ds.calib.K_for(414, 215)[[0, 1], [0, 1]], K[[0, 1], [0, 1]] / 4)


# --------------------------------------------------------------------------- PCD variants
def _lzf_literals(data: bytes) -> bytes:
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def test_pcd_ascii_and_binary_compressed(tmp_path):
    xyz = np.array([[1.0, 2.0, 3.0], [-4.5, 0.25, 10.0], [np.nan, 0, 0]], np.float32)
    ascii_pcd = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\n"
                 "HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
                 + "".join(" ".join(str(v) for v in r) + "\n" for r in xyz))  # fmt: skip
    (tmp_path / "a.pcd").write_text(ascii_pcd)
    np.testing.assert_allclose(read_pcd_xyz(tmp_path / "a.pcd"), xyz[:2])
    cols = b"".join(np.ascontiguousarray(xyz[:, k]).tobytes() for k in range(3))
    comp = _lzf_literals(cols)
    head = ascii_pcd.split("DATA")[0] + "DATA binary_compressed\n"
    (tmp_path / "c.pcd").write_bytes(head.encode() + np.array([len(comp), len(cols)], "<u4")
                                     .tobytes() + comp)  # fmt: skip
    np.testing.assert_allclose(read_pcd_xyz(tmp_path / "c.pcd"), xyz[:2])
    # a back reference: "abcabcabc" = literals "abc" + copy 6 from distance 3
    assert lzf_decompress(bytes([2]) + b"abc" + bytes([(4 << 5) | 0, 2]), 9) == b"abcabcabc"
    (tmp_path / "b.pcd").write_bytes(pcd_bytes(xyz[:2], np.array([3, 7])))
    f = read_pcd(tmp_path / "b.pcd")
    assert f["label"].tolist() == [3, 7] and f["x"].dtype == np.float32


# --------------------------------------------------------------------------- bad input
def _rewrite_npy(path: Path, fn) -> None:
    np.save(path, fn(np.load(path)))


def _first_line_broken(p: Path) -> None:
    lines = p.read_text().splitlines()
    lines[2] = "1509012003100000.png extra"
    p.write_text("\n".join(lines) + "\n")


def _drop_paired_satellite(r: Path) -> None:
    k = int(np.load(r / LOG / "info_files" / "groundview_satellite_pair.npy")[0])
    next((r / LOG / "Satellite_Images_18").glob(f"satellite_{k}_*.png")).unlink()


INIT_CASES = {
    "missing log folder": (lambda r: shutil.rmtree(r / LOG), LOG, "log folder"),
    "missing intrinsics": (lambda r: (r / "V2" / "cameraFrontLeftIntrinsics.yaml").unlink(),
                           "cameraFrontLeftIntrinsics.yaml", "not found"),
    "missing extrinsics": (lambda r: (r / "V2" / "cameraFrontLeft_body.yaml").unlink(),
                           "cameraFrontLeft_body.yaml", "not found"),
    "malformed K": (lambda r: (r / "V2" / "cameraFrontLeftIntrinsics.yaml").write_text(
        "K: [1, 2, 3]\n"), "cameraFrontLeftIntrinsics.yaml", "9 numbers"),
    "malformed rotation": (lambda r: (r / "V2" / "cameraFrontLeft_body.yaml").write_text(
        "transform: {translation: {x: 0, y: 0, z: 0}, rotation: {x: 0, y: 0}}\n"),
        "cameraFrontLeft_body.yaml", "rotation"),
    "malformed names line": (lambda r: _first_line_broken(
        r / LOG / "info_files" / f"{LOG}-FL-names.txt"), f"{LOG}-FL-names.txt:3", "image name"),
    "missing names file": (lambda r: (r / LOG / "info_files" / f"{LOG}-FL-names.txt").unlink(),
                           f"{LOG}-FL-names.txt", "not found"),
    "short gps": (lambda r: _rewrite_npy(r / LOG / "info_files" / "groundview_gps.npy",
                                         lambda a: a[:-1]), "groundview_gps.npy", "shape"),
    "missing yaws": (lambda r: (r / LOG / "info_files" / "groundview_yaws_pose_gt.npy").unlink(),
                     "groundview_yaws_pose_gt.npy", "not found"),
    "nan pitch": (lambda r: _rewrite_npy(r / LOG / "info_files" / "groundview_pitchs_pose_gt.npy",
                                         lambda a: np.r_[a[:1], np.nan, a[2:]]),
                  "groundview_pitchs_pose_gt.npy", "row 1"),
    "gps not degrees": (lambda r: _rewrite_npy(r / LOG / "info_files" / "groundview_gps.npy",
                                               lambda a: a * 1e3), "groundview_gps.npy", "lat/lon"),
    "bad pair": (lambda r: _rewrite_npy(r / LOG / "info_files" / "groundview_satellite_pair.npy",
                                        lambda a: a - 0.5), "groundview_satellite_pair.npy",
                 "integer"),
    "missing satellite image": (_drop_paired_satellite, "satellite_{k}_lat_*",
                                "satellite image not found"),
    "bad satellite name": (lambda r: (r / LOG / "Satellite_Images_18" / "satellite_x.png")
                           .write_bytes(b""), "satellite_x.png", "expected satellite_<i>"),
    "duplicate satellite index": (
        lambda r: shutil.copy(
            next((r / LOG / "Satellite_Images_18").glob("satellite_0_*.png")),
            r / LOG / "Satellite_Images_18"
            / "satellite_0_lat_42.3_long_-83.2_zoom_18_size_640x640_scale_2.png",
        ),
        "satellite_0_lat_",
        "also used by",
    ),
    "missing satellite folder": (lambda r: shutil.rmtree(r / LOG / "Satellite_Images_18"),
                                 "Satellite_Images_18", "not found"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(INIT_CASES))
def test_bad_input_at_open_names_the_file(broken, case):
    breaker, where, what = INIT_CASES[case]
    breaker(broken)
    with pytest.raises(DataError) as err:
        FordCVLDataset(make_cfg(broken))
    msg = str(err.value)
    k = (
        int(np.load(broken / LOG / "info_files" / "groundview_satellite_pair.npy")[0])
        if (broken / LOG).is_dir()
        else 0
    )
    where = where.replace("{k}", str(k))
    assert where in msg and what in msg, msg


def _empty_pcd(r: Path) -> Path:
    p = sorted((r / LOG / "pcd").glob("*.pcd"))[0]
    p.write_bytes(pcd_bytes(np.zeros((0, 3))))
    return p


ITEM_CASES = {
    "frame without points": (_empty_pcd, "no points"),
    "missing pcd": (lambda r: (lambda p: (p.unlink(), p)[1])(
        sorted((r / LOG / "pcd").glob("*.pcd"))[0]), "point file not found"),
    "truncated pcd": (lambda r: (lambda p: (p.write_bytes(p.read_bytes()[:400]), p)[1])(
        sorted((r / LOG / "pcd").glob("*.pcd"))[0]), "data bytes"),
    "missing image": (lambda r: (lambda p: (p.unlink(), p)[1])(
        sorted((r / LOG / f"{LOG}-FL").glob("*.png"))[0]), "front-left image not found"),
    "unreadable satellite": (lambda r: (lambda p: (p.write_bytes(b"not a png"), p)[1])(
        sorted((r / LOG / "Satellite_Images_18").glob("satellite_1_*.png"))[0]),
        "not a readable image"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(ITEM_CASES))
def test_bad_frame_input_names_the_file(broken, fx, case):
    breaker, what = ITEM_CASES[case]
    ds = FordCVLDataset(make_cfg(broken))
    path = breaker(broken)
    idx = 0 if "satellite" not in case else int(np.flatnonzero(fx.pair == 1)[0])
    with pytest.raises(DataError) as err:
        ds[idx]
    msg = str(err.value)
    assert str(path) in msg and what in msg, msg


def test_crop_outside_the_image_is_a_coverage_error(fx):
    ds = FordCVLDataset(make_cfg(fx.root, sample=SampleConfig(sat_size_px=1400)))
    with pytest.raises(SatelliteCoverageError, match="does not fit"):
        ds[0]


def test_fixture_options_are_validated(world, tmp_path):
    w = world
    with pytest.raises(ValueError, match="zoom 18"):
        write_ford_fixture(tmp_path, w["town"], w["drive"], w["frame"],
                           replace(w["sat"], zoom=17), n_frames=1)  # fmt: skip
    fx1 = write_ford_fixture(
        tmp_path / "one",
        w["town"],
        w["drive"],
        w["frame"],
        w["sat"],
        n_frames=1,
        caster=w["caster"],
        options=FordFixtureOptions(log_id="2017-08-04-V2-Log4"),
    )
    ds = FordCVLDataset(
        FordCVLConfig(
            root=str(fx1.root), split="train", sample=SampleConfig(sat_size_px=256, n_points=100)
        )
    )
    assert len(ds) == 1 and ds[0].points_mask.all()
    with pytest.raises(FileExistsError, match="2017-08-04-V2-Log4"):
        write_ford_fixture(
            tmp_path / "one",
            w["town"],
            w["drive"],
            w["frame"],
            w["sat"],
            n_frames=1,
            options=FordFixtureOptions(log_id="2017-08-04-V2-Log4"),
        )

"""build_sample on frames of the shared synthetic world: the whole georeference chain."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from matplotlib.path import Path as PolyPath

from sibcl_fg.data.build import PAD_POINT_CAM, RawFrame, SampleConfig, build_sample, frame_key
from sibcl_fg.data.calib import read_kitti_calib
from sibcl_fg.data.oxts import DataError, read_oxts_packet
from sibcl_fg.data.sample import collate_samples
from sibcl_fg.data.sampling import InitPoseConfig, apply_offset, sample_init_offset
from sibcl_fg.data.satmap import PatchMap, XyzTileMap
from sibcl_fg.geometry.geodesy import oxts_to_poses
from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.geometry.satellite import body_to_sat_uv
from sibcl_fg.synth.world import CLASSES

BUILDING = CLASSES["building"]


def _frame(root: Path, key: str) -> dict:
    date, drive, name = key.split("/")
    d = root / "raw_data" / date / drive
    calib = read_kitti_calib(root / "raw_data" / date)
    oxts = read_oxts_packet(d / "oxts" / "data" / name.replace(".png", ".txt"))
    img = cv2.imread(str(d / "image_02" / "data" / name))[..., ::-1].copy()
    pts = np.fromfile(d / "velodyne_points" / "data" / name.replace(".png", ".bin"), "<f4")
    return {"key": key, "calib": calib, "oxts": oxts, "image": img, "points": pts.reshape(-1, 4)}


def _build(fr: dict, sat, cfg: SampleConfig, **kw):
    o, calib = fr["oxts"], fr["calib"]
    settings = {k: kw.pop(k) for k in ("init_offset", "rng", "init_latlon_yaw") if k in kw}
    args = dict(
        image_rgb=fr["image"],
        K=calib.K,
        points_velo=fr["points"],
        T_velo2cam=calib.T_velo2cam2,
        T_cam2imu=calib.T_cam2imu,
        lat=o[0],
        lon=o[1],
        roll=o[3],
        pitch=o[4],
        yaw=o[5],
        sat=sat,
        timestamp=1.5e9 + 0.25,
        ids={"key": fr["key"], "dataset": "synthetic"},
    )
    args.update(kw)
    return build_sample(RawFrame(**args), cfg, **settings)


def _keys(root: Path, split: str) -> list[str]:
    return [ln.split()[0] for ln in (root / f"{split}_files.txt").read_text().splitlines() if ln]


def _dist_to_outline(xy: np.ndarray, poly: np.ndarray) -> np.ndarray:
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    ap = xy[:, None, :] - a[None]
    t = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)


@pytest.fixture(scope="module")
def maps(synth_root: Path):
    tiles = XyzTileMap(synth_root / "tiles")
    truth = XyzTileMap(synth_root / "truth", suffix="_class.png", mode="raw")
    return tiles, truth


def test_lidar_walls_at_the_true_pose_land_on_building_pixels(synth_root, synth_town, maps):
    """Wall points (labelled from the town's footprints in the town frame, through the OXTS
    pose) are projected by the sample's own chain (points_level, pose_gt, sat_proj) into the
    satellite crop; just behind each wall point (1.5 px further from the vehicle) the truth
    class must be 'building' for >= 90 % of them, and the true pose must beat shifted ones."""
    town, frame = synth_town
    tiles, truth = maps
    keys = [_keys(synth_root, "train")[0], _keys(synth_root, "test1")[-1]]
    shifts = [(de, dn) for de in (-0.4, 0.0, 0.4) for dn in (-0.4, 0.0, 0.4)]
    for key in keys:
        fr = _frame(synth_root, key)
        o = fr["oxts"]
        sat = tiles.crop(o[0], o[1], 512)
        cls = truth.crop(o[0], o[1], 512)
        assert cls.center_latlon == sat.center_latlon
        s = _build(fr, sat, SampleConfig(n_points=200_000))  # keeps every valid point
        m = s.points_mask
        assert 5000 < int(m.sum()) == s.ids["n_valid_points"] < 200_000
        # labels from the town model (independent of the satellite crop)
        T_cam2town = oxts_to_poses(o[None], frame)[0] @ fr["calib"].T_cam2imu
        p = s.points_cam[m].double().numpy() @ T_cam2town[:3, :3].T + T_cam2town[:3, 3]
        wall = np.zeros(len(p), bool)
        b = town.buildings
        for fp, z0, h in zip(b.footprints, b.base_z_m, b.height_m, strict=True):
            wall |= (
                (_dist_to_outline(p[:, :2], fp) < 0.1)
                & (p[:, 2] > z0 + 0.3)
                & (p[:, 2] < z0 + h - 0.2)
            )
        assert wall.sum() > 500
        # geometric control in the town frame: the probe is inside a footprint
        inside = np.zeros(len(p), bool)
        ray = p[:, :2] - oxts_to_poses(o[None], frame)[0][:2, 3]
        probe = p[:, :2] + 1.5 * sat.gamma * ray / np.linalg.norm(ray, axis=1, keepdims=True)
        for fp in b.footprints:
            inside |= PolyPath(fp).contains_points(probe)
        assert inside[wall].mean() > 0.98
        levelled = s.points_level()[m][torch.from_numpy(wall)]
        score = {}
        for de, dn in shifts:
            pose = MapPose(s.pose_gt.data + torch.tensor([de, dn, 0.0]))
            uv = body_to_sat_uv(levelled, pose.data, s.sat_proj).double().numpy()
            uv0 = body_to_sat_uv(torch.zeros(1, 3), pose.data, s.sat_proj).double().numpy()[0]
            d = uv - uv0
            q = np.round(uv + 1.5 * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(int)
            q = np.clip(q, 0, 511)
            score[(de, dn)] = float((cls.image[q[:, 1], q[:, 0]] == BUILDING).mean())
        assert score[(0.0, 0.0)] >= 0.90, score
        assert max(score, key=score.get) == (0.0, 0.0), score


def test_sample_layout_pose_and_georeference(synth_root, maps):
    tiles, _ = maps
    fr = _frame(synth_root, _keys(synth_root, "train")[1])
    o = fr["oxts"]
    sat = tiles.crop(o[0], o[1], 512)
    cfg = SampleConfig()
    s = _build(fr, sat, cfg)
    assert s.image.shape == (3, 375, 1242) and s.image.dtype == torch.float32
    assert 0.0 <= float(s.image.min()) and float(s.image.max()) <= 1.0
    np.testing.assert_allclose(s.image.permute(1, 2, 0).numpy() * 255, fr["image"], atol=1e-3)
    assert s.points_cam.shape == (5000, 3) and s.points_cam.dtype == torch.float32
    assert bool(s.points_mask.all()) and s.points_mask.dtype == torch.bool
    assert s.satellite.shape == (3, 512, 512)
    assert s.sat_proj.c.tolist() == [255.5, 255.5] and s.sat_proj.dtype == torch.float32
    assert s.sat_center_latlon.dtype == torch.float64
    assert tuple(s.sat_center_latlon.tolist()) == sat.center_latlon
    assert s.timestamp.dtype == torch.float64 and float(s.timestamp) == 1.5e9 + 0.25
    assert s.roll_pitch.tolist() == pytest.approx([o[3], o[4]], abs=1e-6)
    np.testing.assert_allclose(s.T_cam2imu.numpy(), fr["calib"].T_cam2imu, atol=1e-6)
    # pose_gt: the GPS point in the crop's local frame (u = c + x / gamma, v = c - y / gamma)
    u, v = (float(x) for x in sat.latlon_to_uv(o[0], o[1]))
    e, n, yaw = s.pose_gt.data.double().tolist()
    assert (255.5 + e / sat.gamma, 255.5 - n / sat.gamma) == pytest.approx((u, v), abs=1e-3)
    assert abs(e) <= 0.5 * sat.gamma + 1e-4 and abs(n) <= 0.5 * sat.gamma + 1e-4
    assert yaw == pytest.approx(o[5], abs=1e-6)
    # every sampled point is valid: depth, image, satellite crop at the true pose
    z = s.points_cam[:, 2]
    assert float(z.min()) >= cfg.min_depth_m and float(z.max()) <= cfg.max_depth_m
    _, in_img = s.camera.project(s.points_cam)
    assert bool(in_img.all())
    uv = body_to_sat_uv(s.points_level(), s.pose_gt.data, s.sat_proj)
    assert bool(s.sat_proj.valid(uv).all())
    # distinct points (no replacement)
    assert len(np.unique(s.points_cam.numpy(), axis=0)) == 5000
    # the init pose: the seeded offset of the frame key
    off = sample_init_offset(fr["key"], cfg.init)
    assert s.ids["init_offset"] == off and frame_key(s.ids) == fr["key"]
    expect = apply_offset(MapPose(s.pose_gt.data.double()), *off)
    np.testing.assert_allclose(s.pose_init.data.double().numpy(), expect.numpy(), atol=1e-5)
    # reproducible, and a given offset is honoured
    s2 = _build(fr, sat, cfg)
    assert torch.equal(s2.points_cam, s.points_cam) and torch.equal(
        s2.pose_init.data, s.pose_init.data
    )
    s3 = _build(fr, sat, cfg, init_offset=(1.0, -2.0, 0.1))
    err = s3.pose_gt.between(s3.pose_init).data.double()
    assert err.tolist() == pytest.approx([-2.0, -1.0, 0.1], abs=1e-5)  # 1 m right = -1 m left
    s4 = _build(fr, sat, SampleConfig(init=InitPoseConfig(seed=7)))
    assert not torch.equal(s4.pose_init.data, s.pose_init.data)
    # batches
    batch = collate_samples([s, s3])
    assert batch.points_cam.shape == (2, 5000, 3) and batch.pose_gt.shape == (2,)


def test_patch_and_tile_crops_give_the_same_sample(synth_root, maps):
    tiles, _ = maps
    key = _keys(synth_root, "test2")[3]
    fr = _frame(synth_root, key)
    o = fr["oxts"]
    date, drive, name = key.split("/")
    patch = PatchMap(synth_root).crop_frame(date, drive, name, o[0], o[1], 512)
    a = _build(fr, patch, SampleConfig())
    b = _build(fr, tiles.crop(o[0], o[1], 512), SampleConfig())
    assert torch.equal(a.satellite, b.satellite)
    assert torch.equal(a.pose_gt.data, b.pose_gt.data)
    assert torch.equal(a.points_cam, b.points_cam)


def test_padding_when_few_points(synth_root, maps):
    tiles, _ = maps
    fr = _frame(synth_root, _keys(synth_root, "train")[2])
    o = fr["oxts"]
    sat = tiles.crop(o[0], o[1], 512)
    few = dict(fr, points=fr["points"][::200])
    s = _build(few, sat, SampleConfig(n_points=5000))
    n_valid = s.ids["n_valid_points"]
    assert 0 < n_valid < 5000
    assert int(s.points_mask.sum()) == n_valid and bool(s.points_mask[:n_valid].all())
    assert bool(torch.isfinite(s.points_cam).all())
    uv = body_to_sat_uv(s.points_level(), s.pose_gt.data, s.sat_proj)
    assert bool(s.sat_proj.valid(uv).all())  # padding repeats valid points
    none = dict(fr, points=np.zeros((0, 4), np.float32))
    s0 = _build(none, sat, SampleConfig(n_points=100))
    assert s0.ids["n_valid_points"] == 0 and not bool(s0.points_mask.any())
    assert s0.points_cam.tolist() == [list(PAD_POINT_CAM)] * 100
    # a small satellite crop (25 m) keeps only the points that project inside it
    full = _build(fr, sat, SampleConfig(n_points=100))
    small = tiles.crop(o[0], o[1], 128)
    s5 = _build(fr, small, SampleConfig(n_points=100))
    assert 0 < s5.ids["n_valid_points"] < full.ids["n_valid_points"]
    uv = body_to_sat_uv(s5.points_level()[s5.points_mask], s5.pose_gt.data, s5.sat_proj)
    assert float(uv.min()) >= 0.0 and float(uv.max()) <= 127.0


def test_resize_scales_K(synth_root, maps):
    tiles, _ = maps
    fr = _frame(synth_root, _keys(synth_root, "train")[3])
    o = fr["oxts"]
    sat = tiles.crop(o[0], o[1], 512)
    native = _build(fr, sat, SampleConfig(n_points=3000))
    small = _build(fr, sat, SampleConfig(n_points=3000, image_size=(621, 188)))
    assert small.image.shape == (3, 188, 621)
    w, h, fx, fy, cx, cy = small.camera.data.double().tolist()
    K = fr["calib"].K
    sx, sy = 621 / 1242, 188 / 375
    assert (w, h) == (621, 188)
    assert (fx, fy) == pytest.approx((K[0, 0] * sx, K[1, 1] * sy), rel=1e-6)
    assert (cx, cy) == pytest.approx(
        ((K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5), rel=1e-6
    )
    # the same 3-D points project to the scaled pixels
    uv_n, _ = native.camera.project(native.points_cam)
    uv_s, ok = small.camera.project(native.points_cam)
    scale = torch.tensor([sx, sy])
    torch.testing.assert_close(uv_s, (uv_n + 0.5) * scale - 0.5, atol=1e-3, rtol=0)
    assert float(ok.float().mean()) > 0.99
    # the resized image is the area-filtered native one
    ref = cv2.resize(fr["image"], (621, 188), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(small.image.permute(1, 2, 0).numpy() * 255, ref, atol=1e-3)


def test_bad_inputs_raise_data_errors(synth_root, maps):
    tiles, _ = maps
    fr = _frame(synth_root, _keys(synth_root, "train")[0])
    o = fr["oxts"]
    sat = tiles.crop(o[0], o[1], 128)
    with pytest.raises(DataError, match=f"frame {fr['key']}: image must be"):
        _build(dict(fr, image=fr["image"].astype(np.float32)), sat, SampleConfig())
    with pytest.raises(DataError, match="points must be"):
        _build(dict(fr, points=fr["points"][:, :2]), sat, SampleConfig())
    with pytest.raises(DataError, match="T_velo2cam must be a finite"):
        _build(fr, sat, SampleConfig(), T_velo2cam=np.eye(3))
    with pytest.raises(DataError, match="K must be a finite"):
        _build(fr, sat, SampleConfig(), K=np.full((3, 3), math.nan))
    # NaN points are dropped, not propagated
    pts = fr["points"].copy()
    pts[::3, 0] = np.nan
    s = _build(dict(fr, points=pts), sat, SampleConfig(n_points=100))
    assert bool(torch.isfinite(s.points_cam).all())

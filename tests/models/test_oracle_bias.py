"""No convention of the matching chain biases a fix: an oracle feature model, from the truth.

The learned GaFE is replaced by ideal features: the satellite "features" are the one-hot truth
classes of the crop (``truth/18/x/y_class.png`` of the synthetic world, the same window as the
satellite crop), blurred, pooled to each level and L2-normalised; a point's ground feature at a
level is that level's map at the point's true satellite pixel. Everything else is the real
chain: the KITTI-CVL loader (LiDAR -> camera -> IMU -> levelled frame, the crop's georeference,
crop jitter), the satellite-rotation augmentation (which turns the map frame, so one drive
gives every heading on the map), the exhaustive search and the LM with its feature-level pixel
mapping. Started at the truth, the oracle must stay there, and from a +-5 m / +-10 deg prior it
must get back: the signed mean errors in the vehicle frame (lateral, longitudinal, yaw) and in
the map frame (east, north) are reported and must be ~0. A sign or half-pixel convention error
anywhere in that chain (rotation direction, row/column order, the level mapping ``(uv + 0.5) s
- 0.5``, the search's lattice) shows up as a bias here. (The data chain itself, LiDAR points
landing on the matching truth class, is tested in ``tests/data/test_kitti.py``.)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sibcl_fg.data.augment import rotate_satellite
from sibcl_fg.data.build import SampleConfig
from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset
from sibcl_fg.data.sample import Sample, collate_samples
from sibcl_fg.data.sampling import apply_offset
from sibcl_fg.data.satmap import XyzTileMap
from sibcl_fg.eval.metrics import frame_errors
from sibcl_fg.geometry.satellite import body_to_sat_uv
from sibcl_fg.solver.lm import LevelInput, LMSolver, SolverConfig, bilinear_sample
from sibcl_fg.solver.search import SearchConfig, pose_search

S = 256  # crop px
STRIDES = (16, 4, 1)
N_CLASSES = 32


def _class_features(cls: np.ndarray) -> torch.Tensor:
    """(K, S, S) blurred one-hot classes (a smooth, distinctive 'feature map')."""
    onehot = F.one_hot(torch.from_numpy(cls.astype(np.int64)), N_CLASSES).permute(2, 0, 1)
    x = onehot.float()[None]
    k = torch.tensor([1.0, 4.0, 6.0, 4.0, 1.0])
    k = (k[:, None] * k[None, :]) / 256.0
    w = k.expand(N_CLASSES, 1, 5, 5).contiguous()
    for _ in range(2):
        x = F.conv2d(F.pad(x, (2, 2, 2, 2), mode="replicate"), w, groups=N_CLASSES)
    return x[0]


def _levels(sample: Sample) -> tuple[list[LevelInput], torch.Tensor]:
    """Oracle levels of a (batched) sample whose ``satellite`` holds class features."""
    sat = sample.satellite  # (B, K, S, S)
    pts = sample.points_level()
    uv = body_to_sat_uv(pts, sample.pose_gt.data, sample.sat_proj)
    levels = []
    for s in STRIDES:
        Fl = F.avg_pool2d(sat, s) if s > 1 else sat
        Fl = Fl / Fl.norm(dim=1, keepdim=True).clamp(min=1e-6)
        B, _, h, w = Fl.shape
        uv_l = (uv + 0.5) * (w / S) - 0.5  # the solver's crop -> level mapping
        f, _, inside = bilinear_sample(Fl, uv_l)  # the point's feature at its true place
        f = f / f.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        levels.append(LevelInput(F_sat=Fl, A_sat=torch.ones(B, 1, h, w), f_grd=f,
                                 a_grd=torch.ones(f.shape[:2]),
                                 grd_valid=inside & sample.points_mask))  # fmt: skip
    return levels, pts


def _variants(root: Path) -> list[Sample]:
    """Every frame of both drives, crop jittered by up to 10 m, turned to 4 map headings."""
    variants = []
    classes = XyzTileMap(root / "truth", 18, 2, mode="raw", suffix="_class.png")
    for split in ("train", "test1"):
        cfg = SampleConfig(n_points=1500, sat_size_px=S, crop_jitter_m=10.0)
        ds = KittiCVLDataset(KittiCVLConfig(root=root, split=split, layout="tiles", sample=cfg))
        for i in range(len(ds)):
            s = ds[i]
            lat, lon = (float(v) for v in s.sat_center_latlon)
            crop = classes.crop(lat, lon, S)  # the crop's own centre: the same window
            assert abs(crop.center_latlon[0] - lat) < 1e-9
            s.satellite = _class_features(np.asarray(crop.image))
            rng = np.random.default_rng(i)
            for quarter in range(4):
                r = rotate_satellite(s, quarter * math.pi / 2 + rng.uniform(-0.3, 0.3))
                d = rng.uniform(-1, 1, 3) * np.array([5.0, 5.0, math.radians(10)])
                r.pose_init = apply_offset(r.pose_gt, *d)
                variants.append(r)
    return variants


def _bias(batch: Sample, pose: torch.Tensor) -> dict[str, float]:
    e = frame_errors(batch, pose)
    ok = np.hypot(e["lateral"], e["longitudinal"]) < 3.0  # a lost fix is not a bias
    out = {k: float(np.mean(e[k][ok])) for k in ("lateral", "longitudinal", "yaw_deg")}
    out.update({k: float(np.mean(e[k][ok])) for k in ("east", "north")})
    out["kept"] = float(ok.mean())
    return out


@pytest.fixture(scope="module")
def oracle_batch(synth_root: Path) -> Sample:
    return collate_samples(_variants(synth_root))


def test_oracle_from_the_truth_has_no_bias(oracle_batch: Sample) -> None:
    batch = oracle_batch
    levels, pts = _levels(batch)
    solver = LMSolver(SolverConfig(iterations=20, learn_damping=False), n_levels=3).eval()
    res = solver(pts, batch.points_mask, batch.sat_proj, S, batch.pose_gt.data.clone(), levels)
    b = _bias(batch, res.pose)
    print("oracle bias from the truth:", b)
    assert b["kept"] == 1.0
    for k in ("lateral", "longitudinal", "east", "north"):
        assert abs(b[k]) < 0.05, b
    assert abs(b["yaw_deg"]) < 0.1, b


def test_oracle_search_and_lm_from_the_prior_have_no_bias(oracle_batch: Sample) -> None:
    batch = oracle_batch
    levels, pts = _levels(batch)
    lv = levels[0]
    res = pose_search(lv.F_sat, lv.A_sat, lv.f_grd, lv.a_grd, lv.grd_valid, pts,
                      batch.points_mask, batch.pose_init.data, batch.sat_proj, S,
                      SearchConfig(), 0.02)  # fmt: skip
    b_search = _bias(batch, res.poses[:, 0])
    solver = LMSolver(SolverConfig(iterations=20, learn_damping=False), n_levels=3).eval()
    out = solver(pts, batch.points_mask, batch.sat_proj, S, res.poses[:, 0], levels, 1)
    b = _bias(batch, out.pose)
    print("oracle bias, search:", b_search, "search + LM:", b)
    assert b_search["kept"] >= 0.9 and b["kept"] >= 0.9
    for k in ("lateral", "longitudinal", "east", "north"):
        assert abs(b_search[k]) < 0.6, b_search  # lattice 1.6 m: quantisation is +-0.8 m
        assert abs(b[k]) < 0.1, b
    assert abs(b["yaw_deg"]) < 0.2, b

"""SIBCLModel end to end: outputs, points, failure handling, and overfitting a few samples."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from sibcl_fg.config import ConfigError, from_dict
from sibcl_fg.data.sample import Sample, collate_samples
from sibcl_fg.geometry.camera import Camera
from sibcl_fg.geometry.map_pose import MapPose, pose_errors
from sibcl_fg.geometry.pose import Pose
from sibcl_fg.geometry.satellite import SatelliteProjection
from sibcl_fg.models import GaFE, ModelConfig, SIBCLModel, count_parameters
from sibcl_fg.models.sibcl import FLAT_GROUND_HEIGHT_M, flat_ground_points
from sibcl_fg.solver.lm import SolverConfig

R_CAM2IMU = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # camera (x right, y down, z fwd)
SMALL = {"channels": (16, 16, 8), "solver": SolverConfig(iterations=5), "mode": "lm"}
SEARCH = {**SMALL, "mode": "search"}


def make_sample(
    H: int = 48, W: int = 160, S: int = 64, N: int = 200, n_valid: int | None = None, seed: int = 0
) -> Sample:
    """A hand-made sample: random images, points 3-12 m ahead seen inside the image, a
    0.4 m/px crop of S px (+-12.8 m for S = 64)."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * W
    cam = Camera(torch.tensor([W, H, f, f, (W - 1) / 2, (H - 1) / 2]))
    uv = torch.rand(N, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])
    z = 3 + torch.rand(N, generator=g) * 9
    points = cam.unproject(uv, z)
    mask = torch.ones(N, dtype=torch.bool)
    if n_valid is not None:
        mask[n_valid:] = False
    return Sample(
        image=torch.rand(3, H, W, generator=g),
        camera=cam,
        points_cam=points,
        points_mask=mask,
        satellite=torch.rand(3, S, S, generator=g),
        sat_proj=SatelliteProjection.from_gamma(torch.tensor(0.4), S),
        sat_center_latlon=torch.tensor([49.0, 8.4], dtype=torch.float64),
        T_cam2imu=Pose.from_Rt(R_CAM2IMU, torch.tensor([1.0, 0.3, 0.7])),
        roll_pitch=torch.tensor([0.01, -0.02]),
        pose_gt=MapPose(torch.tensor([0.5, -0.3, 0.4])),
        pose_init=MapPose(torch.tensor([1.5, 0.7, 0.45])),
        timestamp=torch.tensor(1.5e9, dtype=torch.float64),
        ids={"key": f"handmade/{seed}"},
    )


def test_model_config() -> None:
    cfg = from_dict(
        ModelConfig, {"encoder": "vgg16", "strides": [16, 4, 1], "solver": {"iterations": 7}}
    )
    assert cfg.strides == (16, 4, 1) and cfg.solver.iterations == 7
    for bad in ({"encoder": "resnet"}, {"points": "stereo"}, {"strides": [1, 4, 16]},
                {"strides": [16, 4], "channels": [8, 8, 8]}, {"pretrained": "x.pth"}):  # fmt: skip
        with pytest.raises(ConfigError):
            from_dict(ModelConfig, bad)


def test_forward_keys_and_shapes() -> None:
    torch.manual_seed(0)
    B, N = 2, 200
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    model = SIBCLModel(ModelConfig(**SMALL))
    pred = model(batch)
    for key in (
        "pose",
        "failed",
        "covariance",
        "iterates",
        "level_poses",
        "solver",
        "features",
        "timing",
    ):
        assert key in pred, key
    assert pred["pose"].shape == (B, 3) and pred["failed"].shape == (B,)
    assert pred["failed"].dtype == torch.bool and not bool(pred["failed"].any())
    assert pred["covariance"].shape == (B, 3, 3)
    assert len(pred["level_poses"]) == 3 and all(p.shape == (B, 3) for p in pred["level_poses"])
    assert 3 <= len(pred["iterates"]) <= 15
    for view, (h, w) in (("grd", (48, 160)), ("sat", (64, 64))):
        levels = pred["features"][view]
        assert len(levels) == 3
        for (f, a), s, c in zip(levels, (16, 4, 1), (16, 16, 8), strict=True):
            assert f.shape == (B, c, math.ceil(h / s), math.ceil(w / s))
            assert a.shape == (B, 1, math.ceil(h / s), math.ceil(w / s))
    lv = pred["levels"][-1]
    assert lv.f_grd.shape == (B, N, 8) and lv.a_grd.shape == (B, N) and lv.grd_valid.all()
    assert set(pred["timing"]) == {"gafe_ms", "search_ms", "lm_ms"} and all(
        v >= 0 for v in pred["timing"].values()
    )
    loss = model.loss(batch, pred)
    assert set(loss) >= {"total", "rprb", "pab", "beta"}
    assert torch.isfinite(loss["total"]) and loss["total"].requires_grad
    loss["total"].backward()
    grads = [p.grad for p in model.gafe.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert float(sum(g.abs().sum() for g in grads)) > 0
    # predict: no autograd
    out = model.predict(batch)
    assert not out["pose"].requires_grad


def test_ground_features_are_sampled_at_the_projections() -> None:
    batch = collate_samples([make_sample(seed=3)])
    model = SIBCLModel(ModelConfig(**SMALL)).eval()
    pred = model.predict(batch)
    uv, _ = batch.camera.project(batch.points_cam)
    f1, _ = pred["features"]["grd"][-1]  # stride 1: a pixel centre at an integer uv
    i = 17
    u, v = uv[0, i].round().long().tolist()
    batch.points_cam[0, i] = batch.camera.unproject(
        torch.tensor([[float(u), float(v)]]), torch.tensor([7.0])
    )[0, 0]
    pred = model.predict(batch)
    f1, _ = pred["features"]["grd"][-1]
    assert torch.allclose(pred["levels"][-1].f_grd[0, i], f1[0, :, v, u], atol=1e-5)


def test_satellite_side_not_a_multiple_of_16_is_padded() -> None:
    batch = collate_samples([make_sample(seed=0, S=72)])
    model = SIBCLModel(ModelConfig(**SMALL))
    pred = model(batch)
    assert pred["sat_size_px"] == 80
    assert [tuple(f.shape[-2:]) for f, _ in pred["features"]["sat"]] == [(5, 5), (20, 20), (80, 80)]
    assert not bool(pred["failed"].any())
    assert torch.isfinite(model.loss(batch, pred)["total"])


def test_shared_vs_separate_weights() -> None:
    shared = SIBCLModel(ModelConfig(**SMALL))
    separate = SIBCLModel(ModelConfig(shared_weights=False, **SMALL))
    n_gafe = count_parameters(GaFE("light", channels=(16, 16, 8)))
    assert separate.count_parameters() == shared.count_parameters() + n_gafe
    assert shared.gafe_sat is None and separate.gafe_sat is not None
    assert any(k.startswith("gafe_sat.") for k in separate.state_dict())
    batch = collate_samples([make_sample(seed=0)])
    assert separate(batch)["pose"].shape == (1, 3)


def test_too_few_points_fail_without_exception() -> None:
    batch = collate_samples(
        [make_sample(seed=0), make_sample(seed=1, n_valid=5), make_sample(seed=2, n_valid=0)]
    )
    model = SIBCLModel(ModelConfig(**SMALL))
    pred = model(batch)
    assert pred["failed"].tolist() == [False, True, True]
    assert torch.isfinite(pred["pose"]).all()
    assert torch.allclose(pred["pose"][1:], batch.pose_init.data[1:])
    assert not torch.isnan(pred["covariance"]).any()
    loss = model.loss(batch, pred)
    assert torch.isfinite(loss["total"])
    loss["total"].backward()
    model.eval()
    assert model.predict(batch)["failed"].tolist() == [False, True, True]


def test_flat_ground_points() -> None:
    batch = collate_samples([make_sample(seed=0, S=160), make_sample(seed=1, S=160)])
    pts, mask = flat_ground_points(batch.camera, 300)
    assert pts.shape == (2, 300, 3) and bool(mask.all())
    assert torch.allclose(pts[..., 1], torch.full((2, 300), FLAT_GROUND_HEIGHT_M), atol=1e-5)
    assert bool((pts[..., 2] > 0).all()) and bool((pts[..., 2] <= 40.0 + 1e-3).all())
    uv, valid = batch.camera.project(pts)
    assert bool(valid.all()) and bool((uv[..., 1] > batch.camera.c[:, None, 1]).all())
    pts2, _ = flat_ground_points(batch.camera, 300)
    assert torch.equal(pts, pts2)  # deterministic
    # a camera whose image lies entirely above the horizon: no point, the frame fails
    up = Camera(batch.camera.data.clone())
    up.data[:, 5] = 500.0
    _, none = flat_ground_points(up, 50)
    assert not bool(none.any())
    model = SIBCLModel(ModelConfig(points="flat_ground", **SMALL))
    pred = model(batch)
    assert bool(pred["points_mask"].all()) and not bool(pred["failed"].any())
    assert torch.isfinite(model.loss(batch, pred)["total"])
    batch.camera = up
    assert bool(model(batch)["failed"].all())


def test_loss_without_pab() -> None:
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    model = SIBCLModel(ModelConfig(pab=False, **SMALL))
    loss = model.loss(batch, model(batch))
    assert loss["pab"].item() == 0.0
    assert loss["total"].item() == pytest.approx(loss["rprb"].item(), rel=1e-6)


def test_contrast_loss_enters_the_total_with_its_weight() -> None:
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    torch.manual_seed(0)
    model = SIBCLModel(ModelConfig(contrast_weight=0.5, **SMALL))
    pred = model(batch)
    on = model.loss(batch, pred)
    model.cfg.contrast_weight = 0.0
    off = model.loss(batch, pred)
    assert off["contrast"].item() == 0.0 and on["contrast"].item() > 0.0
    want = off["total"].item() + 0.5 * on["contrast"].item()
    assert on["total"].item() == pytest.approx(want, rel=1e-5)
    with pytest.raises(ConfigError, match="contrast_tau"):
        from_dict(ModelConfig, {"contrast_tau": 0})


# ------------------------------------------------------------------ overfitting the synthetic world
@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic world (2 drives x 2 frames, ~6 s): `sibcl-fg synth`'s pipeline."""
    from sibcl_fg.synth.export import synthesize

    root = tmp_path_factory.mktemp("tiny_world")
    synthesize(root, style="suburb", seed=11, n_drives=2, frames=2, size_m=100.0, margin_m=60.0)
    return root


def test_tiny_model_overfits_two_synthetic_samples(tiny_world: Path) -> None:
    from sibcl_fg.data.build import SampleConfig
    from sibcl_fg.data.kitti import KittiCVLConfig, KittiCVLDataset
    from sibcl_fg.data.sampling import InitPoseConfig

    init = InitPoseConfig(lateral_m=2.0, longitudinal_m=2.0, yaw_deg=5.0)
    sample_cfg = SampleConfig(image_size=(256, 80), sat_size_px=128, n_points=500, init=init)
    ds = KittiCVLDataset(
        KittiCVLConfig(root=tiny_world, split="train", layout="tiles", sample=sample_cfg)
    )
    assert len(ds) >= 2
    batch = collate_samples([ds[0], ds[1]])
    torch.manual_seed(0)
    model = SIBCLModel(ModelConfig(**SMALL))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        pred = model(batch)
        loss = model.loss(batch, pred)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
        losses.append(loss["total"].item())
    assert all(math.isfinite(v) for v in losses)
    end = sum(losses[-3:]) / 3
    assert end < 0.6 * losses[0], losses
    # and the refined poses are close to the truth on these (memorised) frames
    err = pose_errors(pred["pose"].detach(), batch.pose_gt.data)
    init_err = pose_errors(batch.pose_init.data, batch.pose_gt.data)
    pos = torch.hypot(err["lateral"], err["longitudinal"])
    pos0 = torch.hypot(init_err["lateral"], init_err["longitudinal"])
    assert bool((pos < 0.5 * pos0).all()), (pos, pos0)


def test_search_mode_searches_then_refines_the_finer_levels() -> None:
    torch.manual_seed(0)
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    model = SIBCLModel(ModelConfig(**SEARCH))
    pred = model(batch)
    res = pred["search"]
    assert res is not None and res.poses.shape == (2, 3, 3) and not res.failed.any()
    # the LM starts from the search's best hypothesis and runs the two finer levels only
    assert torch.equal(pred["pose_start"], res.poses[:, 0])
    assert len(pred["level_poses"]) == 2
    assert pred["quality"].shape == (2,) and bool(
        ((pred["quality"] >= 0) & (pred["quality"] <= 1)).all()
    )
    loss = model.loss(batch, pred)
    assert float(loss["search_nll"]) > 0
    loss["total"].backward()
    assert model.search_log_tau.grad is not None and float(model.search_log_tau.grad.abs()) > 0
    coarse = model.gafe.adapt[0].weight.grad  # the coarse level is trained by the search
    assert coarse is not None and float(coarse.abs().sum()) > 0
    # top-k refinement at test time keeps, per element, the hypothesis of lowest final cost
    model.eval()
    model.cfg.search.refine_top_k = 3
    out = model.predict(batch)
    assert out["pose"].shape == (2, 3) and torch.isfinite(out["pose"]).all()
    single = SIBCLModel(ModelConfig(**SEARCH))
    single.load_state_dict(model.state_dict())
    single.eval()
    one = single.predict(batch)
    assert bool((out["cost"] <= one["cost"] + 1e-5).all())


def test_search_mode_fails_cleanly_and_min_quality_marks_fixes_failed() -> None:
    batch = collate_samples(
        [make_sample(seed=0), make_sample(seed=1, n_valid=5), make_sample(seed=2, n_valid=0)]
    )
    model = SIBCLModel(ModelConfig(**SEARCH))
    pred = model(batch)
    assert pred["failed"].tolist() == [False, True, True]
    assert torch.isfinite(pred["pose"]).all()
    assert torch.isfinite(model.loss(batch, pred)["total"])
    strict = SIBCLModel(ModelConfig(**SEARCH, min_quality=1.0))
    assert bool(strict(batch)["failed"].all())


def test_old_checkpoints_without_the_search_temperature_still_load(tmp_path: Path) -> None:
    from sibcl_fg.checkpoint import load_state_checked

    model = SIBCLModel(ModelConfig(**SEARCH))
    state = {k: v for k, v in model.state_dict().items() if k != "search_log_tau"}
    other = SIBCLModel(ModelConfig(**SEARCH))
    load_state_checked(other, {"model": state, "model_config": {}})
    assert torch.equal(other.search_log_tau, model.search_log_tau)


def test_bf16_autocast_runs_the_features_in_bf16_and_the_solver_in_fp32() -> None:
    from sibcl_fg.train import LossModule

    torch.manual_seed(0)
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    model = SIBCLModel(ModelConfig(**SEARCH))
    seen = {}

    def hook(module, inputs, output) -> None:
        seen.setdefault("dtype", output[0][0].dtype)

    model.gafe.register_forward_hook(hook)
    loss = LossModule(model, "bf16")(batch)  # CPU autocast, as CUDA's
    assert seen["dtype"] == torch.bfloat16
    assert loss["total"].dtype == torch.float32 and torch.isfinite(loss["total"])
    loss["total"].backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pred = model(batch)
    assert pred["pose"].dtype == torch.float32 and pred["covariance"].dtype == torch.float32


def test_point_sets_give_the_same_fix_and_move_with_the_odometry() -> None:
    from sibcl_fg.geometry.satellite import body_to_sat_uv
    from sibcl_fg.models.sibcl import PointSet

    torch.manual_seed(0)
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    model = SIBCLModel(ModelConfig(**SEARCH)).eval()
    own = model.predict(batch)
    ps = model.point_set(batch)
    given = model.predict(batch, points=ps)
    assert torch.equal(given["pose"], own["pose"]) and given["features"]["grd"] == []
    # moved into another frame: the points land where the composed pose puts them
    delta = torch.tensor([[-4.0, 1.5, 0.3], [-2.0, -0.5, -0.2]])
    pose_new = torch.tensor([[0.5, -0.3, 0.4], [1.0, 2.0, -1.0]])
    c, s = torch.cos(pose_new[:, 2]), torch.sin(pose_new[:, 2])
    pose_old = torch.stack([pose_new[:, 0] + c * delta[:, 0] - s * delta[:, 1],
                            pose_new[:, 1] + s * delta[:, 0] + c * delta[:, 1],
                            pose_new[:, 2] + delta[:, 2]], -1)  # fmt: skip
    moved = ps.moved(delta)
    uv_new = body_to_sat_uv(moved.points_level, pose_new, batch.sat_proj)
    uv_old = body_to_sat_uv(ps.points_level, pose_old, batch.sat_proj)
    torch.testing.assert_close(uv_new, uv_old, atol=1e-4, rtol=0)
    # a multi-frame set: all points take part (twice the points at every level)
    both = PointSet.cat([ps, moved])
    out = model.predict(batch, points=both)
    assert out["levels"][-1].f_grd.shape[1] == 2 * ps.f_grd[-1].shape[1]
    assert out["points_level"].shape[1] == 2 * ps.points_level.shape[1]
    assert torch.isfinite(out["pose"]).all()


def test_norm_stats_batch_normalises_each_view_by_its_own_statistics() -> None:
    with pytest.raises(ConfigError, match="norm_stats: expected one of"):
        ModelConfig(norm_stats="instance")
    torch.manual_seed(0)
    running = SIBCLModel(ModelConfig(channels=(16, 16, 8))).eval()
    batch = SIBCLModel(ModelConfig(channels=(16, 16, 8), norm_stats="batch"))
    batch.load_state_dict(running.state_dict())
    batch.eval()
    assert not batch.training  # the model is in eval mode, its BatchNorm layers normalise...
    bns = [m for m in batch.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    before = [m.running_var.clone() for m in bns]
    x = torch.rand(1, 3, 64, 64) * 0.2  # a low-variance view, as satellite images are
    with torch.no_grad():
        f_batch = batch.gafe(x)[-1][0]
        f_running = running.gafe(x)[-1][0]
        # ...as training does: the output of a training-mode forward with the same weights
        train_mode = SIBCLModel(ModelConfig(channels=(16, 16, 8)))
        train_mode.load_state_dict(running.state_dict())
        f_train = train_mode.train().gafe(x)[-1][0]
    torch.testing.assert_close(f_batch, f_train)
    assert not torch.allclose(f_batch, f_running, atol=1e-3)
    for m, v in zip(bns, before, strict=True):  # the running averages are untouched
        assert torch.equal(m.running_var, v)
    batch.train()  # training updates them again
    assert all(m.momentum == 0.1 for m in bns)


def test_cov_coef_scales_the_lm_covariance_by_the_fitted_factor() -> None:
    """cov_coef (c0, c1, c2): the fix covariance is the LM's times exp(c0 + c1 logit(peak
    mass) + c2 cost per point), the pose untouched; (0, 0, 0) leaves it as it is; a coefficient
    that is not a finite number is refused."""
    torch.manual_seed(0)
    batch = collate_samples([make_sample(seed=0), make_sample(seed=1)])
    base = SIBCLModel(ModelConfig(**SEARCH))
    base.eval()
    coef = (math.log(4.0), -0.5, 300.0)
    scaled = SIBCLModel(ModelConfig(**SEARCH, cov_coef=coef))
    scaled.load_state_dict(base.state_dict())
    scaled.eval()
    a, b = base.predict(batch), scaled.predict(batch)
    torch.testing.assert_close(a["pose"], b["pose"])
    p = a["peak_mass"].double().clamp(1e-6, 1 - 1e-6)
    factor = torch.exp(coef[0] + coef[1] * torch.logit(p) + coef[2] * a["cost_mean"].double())
    assert bool((factor != 1).all())
    torch.testing.assert_close(b["covariance"].double(),
                               a["covariance"].double() * factor[:, None, None],
                               rtol=1e-5, atol=0)  # fmt: skip
    for bad in ((1.0, float("nan"), 0.0), (1.0, 2.0)):
        with pytest.raises(ConfigError, match="cov_coef: expected 3 finite numbers"):
            ModelConfig(**SEARCH, cov_coef=bad)

"""SIBCL's losses: beta schedule, PAB, reprojection loss, weighted distance."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from sibcl_fg.geometry.satellite import SatelliteProjection, body_to_sat_uv
from sibcl_fg.models.losses import (
    pab_beta,
    pab_loss,
    point_contrast_loss,
    point_costs,
    reprojection_loss,
    robust_distance,
    sample_satellite,
    weighted_distance,
)

GAMMA = 0.2  # m/px


def _setup(B: int = 2, N: int = 300, S: int = 128, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.empty(B, N, 3)
    pts[..., 0] = torch.rand(B, N, generator=g) * 20 + 2  # ahead
    pts[..., 1] = torch.rand(B, N, generator=g) * 16 - 8
    pts[..., 2] = -1.7
    proj = SatelliteProjection.from_gamma(torch.full((B,), GAMMA), S)
    gt = torch.tensor([[1.0, -2.0, 0.3], [0.0, 0.5, -1.0]])[:B]
    return pts, proj, gt


def test_beta_schedule() -> None:
    l = torch.tensor([0.0, 5.0, 9.99, 10.0, 30.0, 50.0, 50.01, 1000.0])
    beta = pab_beta(l, 10.0, 50.0)
    assert beta.tolist() == pytest.approx([0, 0, 0, 10, 30, 50, 50, 50])
    l.requires_grad_(True)
    assert not pab_beta(l).requires_grad  # a weight, never differentiated


def test_pab_loss_values() -> None:
    d_gt = torch.tensor([2.0, 2.0, 2.0, 2.0])
    d_init = torch.tensor([2.0, 4.0, 0.0, 1.0])
    got = pab_loss(d_init, d_gt, alpha=10.0)
    want = [
        math.log(2.0),
        math.log1p(math.exp(-10)),
        math.log1p(math.exp(10)),
        math.log1p(math.exp(5)),
    ]
    assert got.tolist() == pytest.approx(want, rel=1e-5)
    # a perfect match at the truth: no loss, finite
    assert pab_loss(torch.tensor([1.0]), torch.tensor([0.0])).item() == pytest.approx(0.0, abs=1e-6)
    # PAB decreases as the initial pose becomes more distinct
    r = torch.linspace(0.5, 3.0, 6)
    vals = pab_loss(r, torch.ones(6))
    assert bool((vals[1:] < vals[:-1]).all())


def test_reprojection_loss_zero_and_growing() -> None:
    pts, proj, gt = _setup()
    assert torch.allclose(reprojection_loss(pts, proj, gt, gt), torch.zeros(2))
    prev = torch.zeros(2)
    for d in (0.05, 0.2, 0.5, 1.0, 2.0):
        off = gt + torch.tensor([d, 0.0, 0.0])
        cur = reprojection_loss(pts, proj, off, gt, clamp=None)
        assert bool((cur > prev).all())
        prev = cur
        # a pure translation moves every point by d / gamma px
        plain = reprojection_loss(pts, proj, off, gt, robust=None, clamp=None)
        assert torch.allclose(plain, torch.full((2,), d / GAMMA), rtol=1e-4)  # px distance
        assert torch.allclose(cur, robust_distance(torch.tensor((d / GAMMA) ** 2), 2.0), rtol=1e-4)
    for yaw in (0.01, 0.05, 0.2):
        a = reprojection_loss(pts, proj, gt + torch.tensor([0, 0, yaw]), gt, clamp=None)
        b = reprojection_loss(pts, proj, gt + torch.tensor([0, 0, 2 * yaw]), gt, clamp=None)
        assert bool((b > a).all())
    # clamped
    far = reprojection_loss(pts, proj, gt + torch.tensor([10.0, 5.0, 0.5]), gt, clamp=50.0)
    assert torch.allclose(far, torch.full((2,), 50.0))
    # robust ~ d^2 / 2c near zero (0.1 px, c = 2 px)
    small = gt + torch.tensor([0.02, 0.0, 0.0])
    assert reprojection_loss(pts, proj, small, gt)[0].item() == pytest.approx(0.0025, rel=1e-2)


def test_reprojection_loss_mask_and_grad() -> None:
    pts, proj, gt = _setup()
    mask = torch.ones(2, pts.shape[1], dtype=torch.bool)
    mask[1] = False
    pose = (gt + torch.tensor([0.5, -0.3, 0.05])).requires_grad_(True)
    loss = reprojection_loss(pts, proj, pose, gt, mask=mask)
    assert loss[1].item() == 0.0 and loss[0].item() > 0
    loss.sum().backward()
    assert pose.grad is not None and torch.isfinite(pose.grad).all()
    assert bool((pose.grad[0] != 0).all()) and bool((pose.grad[1] == 0).all())


def _level(pts: torch.Tensor, proj: SatelliteProjection, gt: torch.Tensor, S: int, C: int = 8):
    """A smooth random satellite field and ground features equal to it at the true pose."""
    g = torch.Generator().manual_seed(3)
    B = pts.shape[0]
    coarse = torch.randn(B, C, 12, 12, generator=g)
    F_sat = torch.nn.functional.interpolate(
        coarse, size=(S, S), mode="bicubic", align_corners=False
    )
    F_sat = torch.nn.functional.normalize(F_sat, dim=1)
    A_sat = torch.full((B, 1, S, S), 0.8)
    uv = body_to_sat_uv(pts, gt, proj)
    f_grd = sample_satellite(F_sat, uv, S)
    return SimpleNamespace(
        F_sat=F_sat,
        A_sat=A_sat,
        f_grd=f_grd,
        a_grd=torch.full(pts.shape[:2], 0.5),
        grd_valid=torch.ones(pts.shape[:2], dtype=torch.bool),
    )


def _l2(s: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    return s, torch.ones_like(s)


def test_weighted_distance_and_pab() -> None:
    S = 128
    pts, proj, gt = _setup(S=S)
    level = _level(pts, proj, gt, S)
    d_gt = weighted_distance(level, pts, gt, proj, S, robust=_l2)
    assert torch.allclose(d_gt, torch.zeros(2), atol=1e-8)
    init = gt + torch.tensor([3.0, -2.0, 0.2])
    d_init = weighted_distance(level, pts, init, proj, S, robust=_l2)
    assert bool((d_init > 1.0).all())
    # Dis = sum_i w_i rho(|r_i|^2) with w = A_sat * a_grd = 0.4 (checked by hand)
    cost, valid = point_costs(level, pts, init, proj, S, robust=_l2)
    uv = body_to_sat_uv(pts, init, proj)
    r2 = ((sample_satellite(level.F_sat, uv, S) - level.f_grd) ** 2).sum(-1)
    assert torch.allclose(cost, torch.where(valid, 0.4 * r2, torch.zeros_like(r2)), atol=1e-6)
    assert torch.allclose(d_init, cost.sum(-1))
    # a mask removes points
    mask = torch.zeros_like(valid)
    assert torch.allclose(
        weighted_distance(level, pts, init, proj, S, _l2, mask=mask), torch.zeros(2)
    )
    # PAB: near zero when the init is clearly worse; log 2 when indistinguishable
    assert bool((pab_loss(d_init, d_gt + 1e-3) < 1e-3).all())
    assert pab_loss(d_init, d_init)[0].item() == pytest.approx(math.log(2.0))


def test_sample_satellite_convention() -> None:
    """Crop pixel uv -> level pixel (uv + 0.5) * W_l / S - 0.5, bilinear, align_corners=True."""
    S, s = 64, 4
    W = S // s
    v, u = torch.meshgrid(torch.arange(float(W)), torch.arange(float(W)), indexing="ij")
    feat = torch.stack([u, v])[None]
    uv = torch.tensor([[[(5 + 0.5) * s - 0.5, (2 + 0.5) * s - 0.5], [10.3, 40.7]]])
    got = sample_satellite(feat, uv, S)[0]
    assert torch.allclose(got[0], torch.tensor([5.0, 2.0]))
    assert torch.allclose(got[1], (uv[0, 1] + 0.5) / s - 0.5, atol=1e-5)


def test_point_contrast_loss_ranks_the_true_place() -> None:
    """Ground features equal to the satellite's at the truth give a lower InfoNCE than ones
    shuffled between points; a gradient step on the ground features lowers it; masked and
    out-of-crop points take no part; a frame with < 2 valid points gets 0 (finite backward)."""
    S = 128
    pts, proj, gt = _setup(S=S)
    level = _level(pts, proj, gt, S)
    mask = torch.ones(pts.shape[:2], dtype=torch.bool)
    kw = {"n_points": 64, "tau": 0.1, "min_sep_px": 1.0}
    right = point_contrast_loss(level, pts, gt, proj, S, mask, **kw)
    perm = torch.randperm(pts.shape[1], generator=torch.Generator().manual_seed(1))
    shuffled = SimpleNamespace(**{**vars(level), "f_grd": level.f_grd[:, perm]})
    wrong = point_contrast_loss(shuffled, pts, gt, proj, S, mask, **kw)
    assert right.shape == (2,) and bool((right < 0.5 * wrong).all()), (right, wrong)
    assert bool((right < math.log(64)).all())  # better than the uniform guess
    # the loss learns: one gradient step on the ground features lowers it
    f = shuffled.f_grd.clone().requires_grad_(True)
    loss = point_contrast_loss(SimpleNamespace(**{**vars(level), "f_grd": f}), pts, gt, proj,
                               S, mask, **kw).sum()  # fmt: skip
    loss.backward()
    stepped = SimpleNamespace(**{**vars(level), "f_grd": (f - 0.5 * f.grad).detach()})
    assert point_contrast_loss(stepped, pts, gt, proj, S, mask, **kw).sum() < loss
    # only masked points: 0 and a finite gradient
    none = torch.zeros_like(mask)
    none[:, :1] = True
    f = level.f_grd.clone().requires_grad_(True)
    out = point_contrast_loss(SimpleNamespace(**{**vars(level), "f_grd": f}), pts, gt, proj, S,
                              none, **kw)  # fmt: skip
    assert out.tolist() == [0.0, 0.0]
    out.sum().backward()
    assert torch.isfinite(f.grad).all()
    # the masked-out points do not change the loss of the others
    part = mask.clone()
    part[:, 100:] = False
    a = point_contrast_loss(level, pts, gt, proj, S, part, **kw)
    changed = level.f_grd.clone()
    changed[:, 100:] = -changed[:, 100:]
    b = point_contrast_loss(SimpleNamespace(**{**vars(level), "f_grd": changed}), pts, gt, proj,
                            S, part, **kw)  # fmt: skip
    assert torch.allclose(a, b)

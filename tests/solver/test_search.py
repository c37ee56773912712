"""The exhaustive pose search: it finds a known pose, its volume is a distribution with the
conventions of the LM (east / north / yaw, pixel centres), it never raises on bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sibcl_fg.config import ConfigError
from sibcl_fg.geometry.satellite import SatelliteProjection, body_to_sat_uv
from sibcl_fg.solver.lm import _to_level, bilinear_sample
from sibcl_fg.solver.search import (
    SearchConfig,
    node_pose,
    peaks,
    pose_search,
    select_points,
    truth_nll,
)

S = 512  # crop px
HS = 32  # coarse level cells (stride 16)


def _problem(B: int = 2, C: int = 32, N: int = 3000, seed: int = 0):
    """A smooth random unit feature map, points in front of the vehicle, ground features
    sampled from the map at the true pose (a noise-free matching problem)."""
    g = torch.Generator().manual_seed(seed)
    Fm = F.interpolate(
        torch.randn(B, C, 8, 8, generator=g), size=(HS, HS), mode="bicubic", align_corners=False
    )
    Fm = Fm + 0.3 * torch.randn(B, C, HS, HS, generator=g)
    Fm = Fm / Fm.norm(dim=1, keepdim=True)
    A = torch.ones(B, 1, HS, HS)
    proj = SatelliteProjection.from_gamma(torch.full((B,), 0.196, dtype=torch.float64), S).float()
    x = torch.rand(B, N, 1, generator=g) * 45 + 2
    y = (torch.rand(B, N, 1, generator=g) - 0.5) * 40
    pts = torch.cat([x, y, torch.zeros(B, N, 1)], -1)
    gt = torch.tensor([[1.0, -2.0, 0.3], [-3.0, 4.0, -1.2]])[:B]
    uv = body_to_sat_uv(pts, gt, proj)
    uv_l, _ = _to_level(uv, torch.zeros(B, N, 2, 3), (HS, HS), S)
    f, _, inside = bilinear_sample(Fm, uv_l)
    return Fm, A, f, inside, pts, proj, gt


def _search(prob, prior, valid=None, pts=None, cfg=None, **kw):
    """pose_search on a ``_problem`` tuple (ground validity / points replaceable)."""
    Fm, A, f, inside, pts0, proj, _ = prob
    B, N = inside.shape
    return pose_search(Fm, A, f, torch.ones(B, N), inside if valid is None else valid,
                       pts0 if pts is None else pts, torch.ones(B, N, dtype=torch.bool), prior,
                       proj, S, cfg or SearchConfig(), 0.02, **kw)  # fmt: skip


def _run(prior, cfg=None, **kw):
    Fm, A, f, inside, pts, proj, gt = _problem(**kw)
    B, N = inside.shape
    res = pose_search(
        Fm,
        A,
        f,
        torch.ones(B, N),
        inside,
        pts,
        torch.ones(B, N, dtype=torch.bool),
        prior,
        proj,
        S,
        cfg or SearchConfig(),
        0.02,
    )
    return res, gt


def test_search_finds_the_true_pose_from_far_priors() -> None:
    off = torch.tensor([[6.0, -4.0, math.radians(12)], [-7.0, 5.0, math.radians(-20)]])
    gt = _problem()[-1]
    res, gt = _run(gt + off)
    best = res.poses[:, 0]
    assert torch.all((best[:, :2] - gt[:, :2]).norm(dim=-1) < 0.8)  # lattice step 1.57 m
    assert torch.all((best[:, 2] - gt[:, 2]).abs() < math.radians(1.5))
    assert not res.failed.any()
    # a peaked, confident volume: most mass near the best node, no competing mode
    assert torch.all(res.peak_mass > 0.3) and torch.all(res.mode_ratio < 0.1)
    # the volume is a distribution over the poses
    assert torch.allclose(res.log_prob.exp().sum((1, 2, 3)), torch.ones(2), atol=1e-5)
    # the truth is likely under it: far better than a uniform volume
    nll, inside = truth_nll(res, gt + off, gt)
    assert inside.all() and torch.all(nll < math.log(res.log_prob[0].numel()) - 3)


def test_volume_axes_are_east_south_and_counter_clockwise_yaw() -> None:
    """A prior 3 lattice steps east of the truth puts the peak 3 columns west of the centre
    (columns step east), 2 steps north puts it 2 rows south (rows step south), 2 yaw bins
    counter-clockwise puts it 2 bins before the centre bin."""
    gt = _problem()[-1]
    res0, _ = _run(gt.clone())
    step = float(res0.step_m[0])
    R = res0.radius
    yaw_step = math.radians(2.5)
    prior = gt + torch.tensor([[3 * step, 2 * step, 2 * yaw_step]] * 2)
    res, _ = _run(prior)
    k, j, i, _ = peaks(res.logits, 1)
    K = res.yaw_offsets.numel()
    assert torch.all(i[:, 0] == R - 3)
    assert torch.all(j[:, 0] == R + 2)  # the truth is 2 steps south of the prior
    assert torch.all(k[:, 0] == (K - 1) // 2 - 2)
    pose = node_pose(
        prior, k.double(), j.double(), i.double(), res.step_m.double(), res.yaw_offsets, R
    )[:, 0]
    assert torch.allclose(pose.float(), gt, atol=1e-4)


def test_window_masks_nodes_outside_a_smaller_window() -> None:
    Fm, A, f, inside, pts, proj, gt = _problem()
    B, N = inside.shape
    prior = gt + torch.tensor([[8.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    res = _search((Fm, A, f, inside, pts, proj, gt), prior, window_m=torch.tensor([3.0, 11.0]))
    # element 0: the truth is 8 m away, outside its 3 m window: the best pose stays inside it
    assert float((res.poses[0, 0, :2] - prior[0, :2]).abs().max()) <= 3.0 + 1e-4
    # element 1: its 11 m window holds the truth, found; it masks fewer nodes than element 0
    assert float((res.poses[1, 0, :2] - gt[1, :2]).norm()) < 0.8
    assert int(torch.isinf(res.logits[0]).sum()) > int(torch.isinf(res.logits[1]).sum())


def test_too_few_points_or_a_bad_prior_fail_without_raising() -> None:
    Fm, A, f, inside, pts, proj, gt = _problem()
    B, N = inside.shape
    valid = torch.zeros(B, N, dtype=torch.bool)
    valid[1] = True
    prior = gt.clone()
    res = _search((Fm, A, f, inside, pts, proj, gt), prior, valid=valid)
    assert res.failed.tolist() == [True, False]
    assert torch.equal(res.poses[0, 0], prior[0])
    prior[1, 0] = float("nan")
    pts_bad = pts.clone()
    pts_bad[0, :10] = float("inf")
    res = _search((Fm, A, f, inside, pts, proj, gt), prior, pts=pts_bad)
    assert res.failed.tolist() == [False, True]
    assert torch.isfinite(res.logits).all()


def test_select_points_keeps_valid_first_in_order() -> None:
    valid = torch.tensor([[False, True, False, True, True], [True, False, False, False, False]])
    idx, ok = select_points(valid, 3)
    assert idx.tolist() == [[1, 3, 4], [0, 1, 2]]
    assert ok.tolist() == [[True, True, True], [True, False, False]]


def test_search_is_differentiable_into_the_features() -> None:
    Fm, A, f, inside, pts, proj, gt = _problem(B=1, N=800)
    Fm = Fm.clone().requires_grad_(True)
    f = f.clone().requires_grad_(True)
    prior = gt + torch.tensor([[3.0, 2.0, 0.1]])
    res = pose_search(
        Fm,
        A,
        f,
        torch.ones(1, 800),
        inside,
        pts,
        torch.ones(1, 800, dtype=torch.bool),
        prior,
        proj,
        S,
        SearchConfig(),
        0.02,
    )
    nll, _ = truth_nll(res, prior, gt)
    nll.sum().backward()
    assert Fm.grad is not None and float(Fm.grad.abs().sum()) > 0
    assert f.grad is not None and float(f.grad.abs().sum()) > 0


@pytest.mark.parametrize(
    "bad", [{"window_m": 0.0}, {"upsample": 0}, {"refine_top_k": 5, "top_k": 3}, {"tau_init": -1}]
)
def test_config_range_checks(bad: dict) -> None:
    with pytest.raises(ConfigError, match="search."):
        SearchConfig(**bad)


def test_a_window_larger_than_the_crop_is_a_clear_error() -> None:
    Fm, A, f, inside, pts, proj, gt = _problem(B=1, N=100)
    with pytest.raises(ValueError, match=r"larger than the satellite crop.*512 px"):
        pose_search(Fm, A, f, torch.ones(1, 100), inside, pts, torch.ones(1, 100, dtype=torch.bool),
                    gt, proj, S, SearchConfig(window_m=60.0), 0.02)  # fmt: skip


def test_smooth_sizes_the_window_from_the_prior_covariance() -> None:
    from types import SimpleNamespace

    from sibcl_fg.sequential.fixer import SEARCH_MIN_WINDOW_M, search_window

    model = SimpleNamespace(cfg=SimpleNamespace(mode="search"))
    crop = SimpleNamespace(gamma=0.2, size=512)  # +-51.2 m
    st = SimpleNamespace(prior_cov=np.diag([4.0, 1.0, 0.01]))  # sigma 2 m along east
    assert float(search_window(model, st, crop)) == pytest.approx(6.0)
    st.prior_cov = np.diag([1e-4, 1e-4, 1e-6])
    assert float(search_window(model, st, crop)) == SEARCH_MIN_WINDOW_M
    assert float(search_window(model, st, crop, min_window_m=10.0)) == 10.0  # fix_search_min_m
    st.prior_cov = np.diag([1e4, 1e4, 1.0])  # lost: clamped to the crop
    assert float(search_window(model, st, crop)) == pytest.approx(51.2 - 5.0)
    st.prior_cov = None  # the paper's prior box: the model's own window
    assert search_window(model, st, crop) is None
    assert search_window(SimpleNamespace(cfg=SimpleNamespace(mode="lm")), st, crop) is None

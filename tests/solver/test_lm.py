"""Tests for sibcl_fg.solver.lm: the analytic Jacobian, the normal equations, the fast path,
the LM step, convergence on an analytic feature field, failure flags, early stop, covariance
and gradient flow."""

import math

import pytest
import torch
import torch.nn.functional as Fn

from sibcl_fg.geometry.satellite import SatelliteProjection, body_to_sat_uv
from sibcl_fg.solver import (
    FactoredJacobian,
    LevelInput,
    LevelSystem,
    LMSolver,
    SolverConfig,
    build_system,
    damping_lambda,
    hessian_covariance,
    lm_step,
    residuals,
)
from sibcl_fg.solver.analytic import make_scene
from sibcl_fg.solver.robust import ROBUST_COSTS

F64 = torch.float64


@pytest.fixture(autouse=True)
def one_thread():
    """The solver runs many small ops: on a shared 2-core box OpenMP hand-offs dominate, so
    these tests run single-threaded (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# --------------------------------------------------------------------------- fixtures
def smooth_field(B, C, H, W, seed=0, dtype=F64):
    """A smooth random multi-channel map, each pixel L2-normalised."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(B, C, max(2, H // 4), max(2, W // 4), generator=g, dtype=dtype)
    F = Fn.interpolate(coarse, size=(H, W), mode="bicubic", align_corners=True)
    return F / F.norm(dim=1, keepdim=True)


def random_level(B, N, C, H, W, seed=0, dtype=F64, channels_last=False):
    g = torch.Generator().manual_seed(seed + 100)
    F = smooth_field(B, C, H, W, seed, dtype)
    if channels_last:
        F = F.contiguous(memory_format=torch.channels_last)
    A = torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    f = torch.randn(B, N, C, generator=g, dtype=dtype)
    f = f / f.norm(dim=-1, keepdim=True)
    a = torch.rand(B, N, generator=g, dtype=dtype)
    valid = torch.rand(B, N, generator=g) > 0.1
    return LevelInput(F, A, f, a, valid)


def random_points(B, N, seed=0, dtype=F64, spread=12.0):
    g = torch.Generator().manual_seed(seed + 200)
    return (torch.rand(B, N, 3, generator=g, dtype=dtype) * 2 - 1) * spread


def analytic_scene(
    B=3,
    N=2000,
    S=256,
    gamma=0.4,
    strides=(16, 4, 1),
    channels=(16, 16, 8),
    wavelengths=((40, 80), (10, 30), (3, 10)),
    offset=(5.0, 20.0),
    dtype=F64,
    seed=0,
):
    """The library's analytic problem (sibcl_fg.solver.analytic) at test sizes, float64."""
    return make_scene(B, N, S, gamma, strides, channels, wavelengths, offset, dtype, seed)


def solve(solver, sc, **over):
    args = {k: sc[k] for k in ("points", "mask", "proj", "S", "pose_init", "levels")}
    args.update(over)
    return solver(
        args["points"], args["mask"], args["proj"], args["S"], args["pose_init"], args["levels"]
    )


def errors(pose, gt):
    d = pose - gt
    return d[:, :2].norm(dim=-1), torch.rad2deg(d[:, 2]).abs()


@pytest.fixture(scope="module")
def scene():
    return analytic_scene()


# --------------------------------------------------------------------------- Jacobian
def grid_sample_residual(level, points, pose, proj, S):
    """An independent residual: torch's grid_sample (align_corners) at the level pixels."""
    B, C, H, W = level.F_sat.shape
    uv = body_to_sat_uv(points, pose, proj)
    uv_l = torch.stack([(uv[..., 0] + 0.5) * W / S - 0.5, (uv[..., 1] + 0.5) * H / S - 0.5], -1)
    grid = torch.stack([2 * uv_l[..., 0] / (W - 1) - 1, 2 * uv_l[..., 1] / (H - 1) - 1], -1)
    F = Fn.grid_sample(level.F_sat, grid[:, :, None], mode="bilinear", align_corners=True)
    return F[..., 0].transpose(1, 2) - level.f_grd  # (B, N, C)


@pytest.mark.parametrize("hw", [(24, 24), (12, 20)])
def test_analytic_jacobian_matches_autograd(hw):
    B, N, C, S = 2, 60, 7, 96
    level = random_level(B, N, C, *hw, seed=1)
    proj = SatelliteProjection.from_gamma(torch.tensor([0.5, 0.35], dtype=F64), S)
    points = random_points(B, N, seed=1)
    pose = torch.tensor([[1.5, -2.0, 0.4], [-0.7, 1.2, -2.5]], dtype=F64)
    r, J, w, valid = residuals(level, points, pose, proj, S)
    assert isinstance(J, FactoredJacobian)
    assert r.shape == (B, N, C) and J.G.shape == (B, N, C, 2) and J.J_uv.shape == (B, N, 2, 3)
    # valid = inside the map (all 4 neighbours) and grd_valid
    r_ref = grid_sample_residual(level, points, pose, proj, S)
    torch.testing.assert_close(r[valid], r_ref[valid], rtol=0, atol=1e-12)

    def fn(p):
        return grid_sample_residual(level, points, p, proj, S)

    J_auto = torch.autograd.functional.jacobian(fn, pose)  # (B, N, C, B, 3)
    J_auto = torch.stack([J_auto[b, :, :, b] for b in range(B)])  # (B, N, C, 3)
    J_mat = J.materialize()
    assert valid.sum() > 0.5 * B * N
    torch.testing.assert_close(J_mat[valid], J_auto[valid], rtol=0, atol=1e-6)
    assert (J_mat[~valid] == 0).all() and (r[~valid] == 0).all()
    assert (w[~valid] == 0).all() and (w[valid] >= 0).all()


def test_jacobian_in_float32_close_to_float64():
    level = random_level(1, 40, 5, 16, 16, seed=3)
    level32 = LevelInput(*(x.float() if x.is_floating_point() else x for x in _fields(level)))
    proj = SatelliteProjection.from_gamma(0.5, 64)
    pts, pose = random_points(1, 40, seed=3), torch.tensor([[0.5, 0.2, 0.1]], dtype=F64)
    r, J, _, valid = residuals(level, pts, pose, proj, 64)
    r32, J32, _, valid32 = residuals(level32, pts.float(), pose.float(), proj.float(), 64)
    assert (valid == valid32).all()
    torch.testing.assert_close(J32.materialize().double(), J.materialize(), rtol=0, atol=1e-4)


def _fields(level):
    return level.F_sat, level.A_sat, level.f_grd, level.a_grd, level.grd_valid


# --------------------------------------------------------------------------- normal equations
def test_build_system_equals_materialised_normal_equations():
    B, N, C, S = 2, 80, 6, 64
    level = random_level(B, N, C, 16, 16, seed=2)
    proj = SatelliteProjection.from_gamma(torch.tensor([0.5, 0.6], dtype=F64), S)
    points, pose = (
        random_points(B, N, seed=2),
        torch.tensor([[1.0, 0.5, 0.3], [0, -1, 2.0]], dtype=F64),
    )
    r, J, w, valid = residuals(level, points, pose, proj, S)
    Jm = J.materialize()
    for name in ROBUST_COSTS:
        H1, g1, c1 = build_system(r, J, w, name, 0.3)
        H2, g2, c2 = build_system(r, Jm, w, name, 0.3)
        rho, rho_p = ROBUST_COSTS[name]((r * r).sum(-1), 0.3)
        Wt = torch.diag_embed(w * rho_p)  # (B, N, N)
        Jflat = Jm  # (B, N, C, 3): J^T W J = sum_i W_i J_i^T J_i
        H_ref = torch.stack(
            [sum(Wt[b, i, i] * Jflat[b, i].T @ Jflat[b, i] for i in range(N)) for b in range(B)]
        )
        g_ref = torch.stack(
            [sum(Wt[b, i, i] * Jflat[b, i].T @ r[b, i] for i in range(N)) for b in range(B)]
        )
        for H, g in ((H1, g1), (H2, g2)):
            torch.testing.assert_close(H, H_ref, rtol=1e-10, atol=1e-10)
            torch.testing.assert_close(g, g_ref, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(c1, (w * rho).sum(-1))
        torch.testing.assert_close(c2, c1)
        assert torch.allclose(H1, H1.transpose(-1, -2))


@pytest.mark.parametrize("channels_last", [True, False])
@pytest.mark.parametrize("robust", ["barron", "huber"])
def test_fast_path_matches_reference(channels_last, robust):
    """LevelSystem (cached polynomial coefficients, planar) == residuals + build_system, also
    after moves that change some points' cells and with gradients enabled."""
    B, N, C, S = 2, 300, 6, 64
    level = random_level(B, N, C, 16, 16, seed=4, channels_last=channels_last)
    proj = SatelliteProjection.from_gamma(torch.tensor([0.5, 0.4], dtype=F64), S)
    points = random_points(B, N, seed=4)
    mask = torch.rand(B, N, generator=torch.Generator().manual_seed(5)) > 0.05
    system = LevelSystem(level, points, mask, proj, S, robust, 0.2)
    pose = torch.tensor([[1.0, 2.0, 0.3], [-2.0, 1.0, -1.0]], dtype=F64)
    lv = LevelInput(level.F_sat, level.A_sat, level.f_grd, level.a_grd, level.grd_valid & mask)
    for step in [0.0, 0.05, 0.4, 3.0, 0.01]:  # no / few / many / all cells change
        pose = pose + torch.tensor([step, -0.7 * step, 0.02 * step], dtype=F64)
        r, J, w, valid = residuals(lv, points, pose, proj, S)
        H, g, cost = build_system(r, J, w, robust, 0.2)
        ev = system.evaluate(pose, need_cost=True)
        torch.testing.assert_close(ev.H, H, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(ev.g, g, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(ev.cost, cost, rtol=1e-9, atol=1e-9)
        assert (ev.n_valid == valid.sum(-1)).all() and ev.finite.all()
    assert N * B < system.n_gathered < 5 * N * B  # the cache was used


def test_points_outside_the_map_contribute_nothing():
    B, N, C, S = 1, 200, 5, 64
    level = random_level(B, N, C, 16, 16, seed=6)
    proj = SatelliteProjection.from_gamma(0.5, S)
    points = random_points(B, N, seed=6)
    far = points.clone()
    far[0, :50, :2] += 500.0  # 50 points far off the crop, with their (random) features
    pose = torch.tensor([[0.3, -0.2, 0.1]], dtype=F64)
    keep = torch.ones(B, N, dtype=torch.bool)
    keep[0, :50] = False
    lv_keep = LevelInput(level.F_sat, level.A_sat, level.f_grd, level.a_grd, level.grd_valid & keep)
    ev_far = LevelSystem(level, far, torch.ones_like(keep), proj, S).evaluate(pose, True)
    ev_keep = LevelSystem(lv_keep, points, keep, proj, S).evaluate(pose, True)
    torch.testing.assert_close(ev_far.H, ev_keep.H)
    torch.testing.assert_close(ev_far.g, ev_keep.g)
    torch.testing.assert_close(ev_far.cost, ev_keep.cost)
    assert int(ev_far.n_valid) == int(ev_keep.n_valid)


# --------------------------------------------------------------------------- LM step
def test_lm_step_solves_damped_system_and_never_raises():
    g0 = torch.Generator().manual_seed(7)
    M = torch.randn(4, 3, 3, generator=g0, dtype=F64)
    H = M @ M.transpose(1, 2) + 0.1 * torch.eye(3, dtype=F64)
    g = torch.randn(4, 3, generator=g0, dtype=F64)
    lam = torch.tensor([0.0, 1e-3, 0.3, 10.0], dtype=F64)
    delta, ok = lm_step(H, g, lam)
    A = H + torch.diag_embed(H.diagonal(dim1=-2, dim2=-1) * lam[:, None])
    torch.testing.assert_close(delta, -torch.linalg.solve(A, g[..., None])[..., 0])
    assert ok.all()
    # zero, indefinite, non-finite systems in one batch: no exception, finite steps
    Hb = H.clone()
    Hb[0] = 0.0
    Hb[1] = torch.diag(torch.tensor([1.0, -2.0, 0.5], dtype=F64))
    Hb[2, 1, 1] = math.nan
    gb = g.clone()
    gb[0] = 0.0
    gb[3, 2] = math.inf
    delta, ok = lm_step(Hb, gb, 0.1)
    assert torch.isfinite(delta).all()
    assert ok.tolist() == [True, True, False, False]
    assert (delta[0] == 0).all() and (delta[2:] == 0).all()


def test_damping():
    assert math.isclose(float(damping_lambda(torch.tensor(0.0, dtype=F64))), 10**-0.5)
    solver = LMSolver(SolverConfig(), 3)
    assert solver.damping.shape == (3,) and solver.damping.requires_grad
    torch.testing.assert_close(solver.lambdas(), torch.full((3,), 10**-0.5))
    fixed = LMSolver(SolverConfig(learn_damping=False, fixed_lambda=0.01), 2)
    assert not fixed.damping.requires_grad
    torch.testing.assert_close(fixed.lambdas(), torch.full((2,), 0.01))
    assert set(solver.state_dict()) == {"damping"}


# --------------------------------------------------------------------------- the solver
@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_converges_from_5m_20deg(dtype):
    sc = analytic_scene(dtype=dtype)
    solver = LMSolver(SolverConfig(early_stop=False), 3).eval()
    with torch.no_grad():
        res = solve(solver, sc)
    e0_xy, e0_yaw = errors(sc["pose_init"], sc["pose_gt"])
    assert (e0_xy > 4.9).all() and (e0_yaw > 19.9).all()
    e_xy, e_yaw = errors(res.pose, sc["pose_gt"])
    assert not res.failed.any()
    assert (e_xy < 0.01).all(), e_xy
    assert (e_yaw < 0.01).all(), e_yaw
    assert len(res.iterates) == 60 and len(res.level_poses) == 3 and res.iterations == [20] * 3
    assert res.pose.dtype == dtype and res.covariance.shape == (3, 3, 3)
    # coarse to fine: each level starts from the previous one and improves on it
    lvl = [errors(p, sc["pose_gt"])[0].max() for p in res.level_poses]
    assert lvl[0] < 0.5 and lvl[2] <= lvl[0]
    torch.testing.assert_close(res.iterates[-1], res.pose)


@pytest.mark.parametrize("robust", ["cauchy", "huber"])
def test_other_robust_costs_converge(robust):
    sc = analytic_scene(B=2, N=1000)
    solver = LMSolver(SolverConfig(robust=robust, robust_scale=0.3, early_stop=False), 3)
    with torch.no_grad():
        res = solve(solver.eval(), sc)
    e_xy, e_yaw = errors(res.pose, sc["pose_gt"])
    assert (e_xy < 0.01).all() and (e_yaw < 0.01).all()


def test_early_stop_in_eval_mode_only(scene):
    cfg = SolverConfig(early_stop=True, stop_trans_m=1e-3, stop_rot_rad=1e-5)
    solver = LMSolver(cfg, 3)
    with torch.no_grad():
        full = solve(LMSolver(SolverConfig(early_stop=False), 3).eval(), scene)
        early = solve(solver.eval(), scene)
        train = solve(solver.train(), scene)  # training: never stops early
    assert sum(early.iterations) < sum(full.iterations) == 60
    assert train.iterations == [20, 20, 20]
    torch.testing.assert_close(train.pose, full.pose)
    assert (early.pose[:, :2] - full.pose[:, :2]).norm(dim=-1).max() < 1e-3
    assert (early.pose[:, 2] - full.pose[:, 2]).abs().max() < math.radians(0.01)
    assert len(early.iterates) == sum(early.iterations)
    # the default thresholds (paper: 0.01) still land within a few mm
    with torch.no_grad():
        default = solve(LMSolver(SolverConfig(), 3).eval(), scene)
    assert sum(default.iterations) < sum(early.iterations)
    assert (default.pose[:, :2] - full.pose[:, :2]).norm(dim=-1).max() < 5e-3


def test_too_few_points_fail_without_exception(scene):
    sc = dict(scene)
    mask = sc["mask"].clone()
    mask[1, 8:] = False  # 8 usable points < min_points = 10
    solver = LMSolver(SolverConfig(early_stop=False), 3).eval()
    with torch.no_grad():
        res = solve(solver, sc, mask=mask)
        alone = solve(solver, {k: _take(v, [0, 2]) for k, v in sc.items()})
    assert res.failed.tolist() == [False, True, False]
    torch.testing.assert_close(res.pose[1], sc["pose_init"][1])  # input of the failing level
    assert torch.isfinite(res.pose).all() and torch.isfinite(res.cost).all()
    assert all(torch.isfinite(p).all() for p in res.iterates)
    assert not torch.isnan(res.covariance).any()
    assert torch.isinf(res.covariance[1].diagonal()).all()
    torch.testing.assert_close(res.pose[[0, 2]], alone.pose)  # the others are unaffected
    # no usable point at all, and a batch where every element fails
    with torch.no_grad():
        none = solve(solver, sc, mask=torch.zeros_like(mask))
    assert none.failed.all() and torch.isfinite(none.pose).all()


def _take(v, idx):
    if isinstance(v, torch.Tensor):
        return v[idx]
    if isinstance(v, SatelliteProjection):
        return v[torch.tensor(idx)]
    if isinstance(v, list):
        return [LevelInput(*(x[idx] for x in _fields(lv))) for lv in v]
    return v


def test_points_leaving_the_map_fail_the_element():
    sc = analytic_scene(B=2, N=500)
    init = sc["pose_init"].clone()
    init[0, :2] += 400.0  # far off the 100 m crop: no valid point
    with torch.no_grad():
        res = solve(LMSolver(SolverConfig(), 3).eval(), sc, pose_init=init)
    assert res.failed.tolist() == [True, False]
    torch.testing.assert_close(res.pose[0], init[0])


def test_non_finite_inputs_fail_the_element(scene):
    sc = dict(scene)
    levels = [LevelInput(*(x.clone() for x in _fields(lv))) for lv in sc["levels"]]
    levels[0].F_sat[0, :, 4:12, 4:12] = math.nan  # satellite features under the points
    levels[2].f_grd[1, 3, 0] = math.inf  # one ground feature of a usable point
    init = sc["pose_init"].clone()
    with torch.no_grad():
        res = solve(LMSolver(SolverConfig(), 3).eval(), sc, levels=levels, pose_init=init)
        ok = solve(LMSolver(SolverConfig(), 3).eval(), sc)
    assert res.failed.tolist() == [True, True, False]
    assert not torch.isnan(res.pose[1:]).any() and not torch.isnan(res.covariance).any()
    torch.testing.assert_close(res.pose[2], ok.pose[2])
    init[2, 0] = math.nan
    with torch.no_grad():
        res = solve(LMSolver(SolverConfig(), 3).eval(), sc, pose_init=init)
    assert res.failed.tolist() == [False, False, True]


def test_covariance_spd_and_shrinks_with_more_points():
    covs = []
    for n in (500, 2000):
        sc = analytic_scene(B=2, N=n, seed=3)
        with torch.no_grad():
            res = solve(LMSolver(SolverConfig(), 3).eval(), sc)
        cov = res.covariance
        torch.testing.assert_close(cov, cov.transpose(-1, -2))
        assert (torch.linalg.eigvalsh(cov) > 0).all()
        covs.append(cov)
    # 4x the points: the covariance shrinks in every direction (Loewner order)
    assert (torch.linalg.eigvalsh(covs[0] - covs[1]) > 0).all()
    ratio = covs[1].diagonal(dim1=-2, dim2=-1) / covs[0].diagonal(dim1=-2, dim2=-1)
    assert (ratio < 0.5).all()
    torch.testing.assert_close(hessian_covariance(torch.linalg.inv(covs[0])), covs[0])


def test_gradients_flow_through_the_iterations():
    sc = analytic_scene(B=2, N=300, channels=(8, 8, 4), S=128, gamma=0.8, offset=(2.0, 5.0))
    leaves = []
    levels = []
    for lv in sc["levels"]:
        F = lv.F_sat.clone().requires_grad_(True)
        A = (lv.A_sat * 0.9).requires_grad_(True)
        f = lv.f_grd.clone().requires_grad_(True)
        a = (lv.a_grd * 0.8).requires_grad_(True)
        leaves += [F, A, f, a]
        levels.append(LevelInput(F, A, f, a, lv.grd_valid))
    solver = LMSolver(SolverConfig(iterations=3), 3).train()
    res = solve(solver, sc, levels=levels)
    loss = ((res.pose - sc["pose_gt"]) ** 2).sum() + sum(
        ((p - sc["pose_gt"]) ** 2).sum() for p in res.level_poses
    )
    loss.backward()
    for t in [*leaves, solver.damping]:
        assert t.grad is not None and torch.isfinite(t.grad).all()
        assert t.grad.abs().sum() > 0
    assert (solver.damping.grad != 0).all()


def test_num_threads_is_restored():
    sc = analytic_scene(B=1, N=200)
    solver = LMSolver(SolverConfig(iterations=2), 3).eval()
    torch.set_num_threads(2)
    solver.num_threads = 1
    with torch.no_grad():
        a = solve(solver, sc)
    assert torch.get_num_threads() == 2
    solver.num_threads = None
    with torch.no_grad():
        b = solve(solver, sc)
    torch.testing.assert_close(a.pose, b.pose)


def test_input_checks():
    sc = analytic_scene(B=1, N=50)
    with pytest.raises(ValueError, match="levels"):
        solve(LMSolver(SolverConfig(), 2), sc)
    with pytest.raises(ValueError, match="pose_init"):
        solve(LMSolver(SolverConfig(), 3), sc, pose_init=sc["pose_init"][0])
    with pytest.raises(ValueError, match="unknown robust cost"):
        LMSolver(SolverConfig(robust="tukey"), 3)

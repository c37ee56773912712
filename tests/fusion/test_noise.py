"""Noise models of the fusion back end: covariance frames, odometry steps, fixes, NEES."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sibcl_fg.config import ConfigError
from sibcl_fg.fusion import (
    FixConfig,
    OdomNoiseConfig,
    body_to_world_cov,
    fit_cov_scale,
    fix_covariance,
    nees,
    odom_step_covariance,
    world_to_body_cov,
)
from sibcl_fg.fusion.noise import CHI2_3_MEDIAN, chi2_3_cdf, chi2_3_ppf
from sibcl_fg.fusion.se2 import compose, expmap


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random SPD covariances (n, 3, 3) with sigmas ~0.1-2 (m, rad) and correlations."""
    A = rng.normal(size=(n, 3, 3)) * rng.uniform(0.1, 1.0, (n, 3, 1))
    return A @ np.swapaxes(A, -1, -2) + 0.01 * np.eye(3)


def test_chi2_3_quantiles():
    assert chi2_3_ppf(0.5) == pytest.approx(CHI2_3_MEDIAN, abs=1e-9)
    assert chi2_3_ppf(0.999) == pytest.approx(16.266, abs=1e-3)  # the default gate
    assert chi2_3_cdf(7.815) == pytest.approx(0.95, abs=1e-4)


def test_cov_rotation_hand_checked():
    # heading north: body x (forward) = north, body y (left) = west
    C_world = np.array([[4.0, 0.0, 0.3], [0.0, 1.0, 0.0], [0.3, 0.0, 0.01]])
    C_body = world_to_body_cov(C_world, math.pi / 2)
    expected = np.array([[1.0, 0.0, 0.0], [0.0, 4.0, -0.3], [0.0, -0.3, 0.01]])
    np.testing.assert_allclose(C_body, expected, atol=1e-12)
    # heading east: the frames coincide
    np.testing.assert_allclose(world_to_body_cov(C_world, 0.0), C_world, atol=1e-12)


def test_cov_rotation_round_trip_batched():
    rng = np.random.default_rng(0)
    C = random_spd(rng, 50)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(body_to_world_cov(world_to_body_cov(C, yaw), yaw), C, atol=1e-12)
    np.testing.assert_allclose(world_to_body_cov(body_to_world_cov(C, yaw), yaw), C, atol=1e-12)


def test_body_to_world_matches_monte_carlo_of_right_perturbation():
    # X = X_hat * Exp(xi), xi ~ N(0, C_body): the spread of (east, north, yaw) is C_world
    rng = np.random.default_rng(1)
    T_hat = np.array([10.0, -5.0, 2.2])
    C_body = np.diag([0.04, 0.01, 0.02**2])
    C_body[0, 2] = C_body[2, 0] = 0.5 * math.sqrt(0.04 * 0.02**2)
    xi = rng.multivariate_normal(np.zeros(3), C_body, 40000)
    d = compose(np.broadcast_to(T_hat, xi.shape), expmap(xi)) - T_hat
    np.testing.assert_allclose(np.cov(d.T), body_to_world_cov(C_body, T_hat[2]), atol=4e-4)


def test_odom_step_covariance_hand_value_and_growth():
    cfg = OdomNoiseConfig()
    C = odom_step_covariance(np.array([1.0, 0.0, 0.0]), cfg)
    assert C[0, 0] == pytest.approx(0.03**2) and C[1, 1] == pytest.approx(0.03**2)
    assert C[2, 2] == pytest.approx(math.radians(0.06) ** 2)
    assert np.count_nonzero(C - np.diag(np.diag(C))) == 0
    steps = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [2.0, 0.5, 0.0], [2.0, 0.5, 0.2]])
    var = np.diagonal(odom_step_covariance(steps, cfg), axis1=-2, axis2=-1)
    assert np.all(np.diff(var[:3, 0]) > 0) and np.all(np.diff(var[:3, 2]) > 0)  # distance
    assert var[3, 0] == var[2, 0] and var[3, 2] > var[2, 2]  # turning adds only yaw noise
    assert odom_step_covariance(np.zeros((4, 7, 3)), cfg).shape == (4, 7, 3, 3)


def test_odom_startup_steps_get_more_position_noise():
    cfg = OdomNoiseConfig(startup_steps=3, startup_sigma_xy_m=0.3)
    steps = np.tile([1.0, 0.0, 0.0], (5, 1))
    plain = odom_step_covariance(steps, cfg)  # no index: no startup
    var = np.diagonal(odom_step_covariance(steps, cfg, np.arange(5)), axis1=-2, axis2=-1)
    np.testing.assert_allclose(var[:3, :2], (0.03 + 0.3) ** 2)  # sigmas add up
    np.testing.assert_allclose(var[3:, :2], 0.03**2)
    np.testing.assert_allclose(var[:, 2], plain[:, 2, 2])  # yaw untouched
    # a window later in the drive (index >= startup_steps) has none; a scalar index broadcasts
    np.testing.assert_allclose(odom_step_covariance(steps, cfg, 3 + np.arange(5)), plain)
    assert odom_step_covariance(steps[0], cfg, 2)[0, 0] == pytest.approx(0.33**2)
    off = OdomNoiseConfig(startup_steps=0)
    np.testing.assert_allclose(odom_step_covariance(steps, off, np.arange(5)), plain)
    with pytest.raises(ConfigError, match="startup_sigma_xy_m"):
        OdomNoiseConfig(startup_sigma_xy_m=-1.0)


def test_fix_covariance_scale_floor_and_non_finite():
    cfg = FixConfig(cov_scale=4.0, min_sigma_m=0.05, min_sigma_yaw_deg=0.1)
    tiny = np.diag([1e-6, 0.01, 1e-10])
    out = fix_covariance(tiny, cfg)
    np.testing.assert_allclose(np.diag(out), [0.05**2, 0.04, math.radians(0.1) ** 2])
    big = np.array([[1.0, 0.5, 0.01], [0.5, 2.0, 0.02], [0.01, 0.02, 0.01]])
    np.testing.assert_allclose(fix_covariance(big, cfg), 4.0 * big)  # above the floors
    rng = np.random.default_rng(2)
    C = random_spd(rng, 20) * 1e-4  # many below the floors, with correlations
    out = fix_covariance(C, FixConfig())
    assert np.linalg.eigvalsh(out[:, :2, :2]).min() >= 0.05**2 * (1 - 1e-9)
    assert np.linalg.eigvalsh(out).min() > 0
    bad = np.stack([np.full((3, 3), np.nan), np.diag([np.inf, 1.0, 1.0])])
    assert not np.isfinite(fix_covariance(bad, cfg)).all((-1, -2)).any()


def test_nees_values_and_invalid_covariances():
    C = np.stack([np.diag([4.0, 1.0, 0.01])] * 4)
    C[2] = np.nan
    C[3] = np.diag([1.0, 1.0, 0.0])  # singular
    e = np.array([[2.0, 1.0, 0.1], [0.0, 0.0, 2 * math.pi + 0.1], [1.0, 1.0, 1.0], [1, 1, 1]])
    d2 = nees(e, C)
    assert d2[0] == pytest.approx(3.0)
    assert d2[1] == pytest.approx(1.0)  # the yaw error is wrapped
    assert np.isnan(d2[2]) and np.isnan(d2[3])


def draw_errors(rng: np.random.Generator, C: np.ndarray, scale: float) -> np.ndarray:
    L = np.linalg.cholesky(scale * C)
    return (L @ rng.normal(size=(len(C), 3, 1)))[..., 0]


def test_fit_cov_scale_recovers_known_scale():
    rng = np.random.default_rng(3)
    C = random_spd(rng, 3000)
    err = draw_errors(rng, C, 4.0)
    assert fit_cov_scale(err, C) == pytest.approx(4.0, rel=0.08)
    assert fit_cov_scale(err, C, quantile=0.7) == pytest.approx(4.0, rel=0.1)
    with pytest.raises(ValueError, match="no finite"):
        fit_cov_scale(err[:2], np.full((2, 3, 3), np.nan))


def test_fit_cov_scale_robust_to_outliers():
    rng = np.random.default_rng(4)
    C = random_spd(rng, 3000)
    err = draw_errors(rng, C, 4.0)
    out = rng.random(len(err)) < 0.2
    err[out] += rng.uniform(20.0, 60.0, (out.sum(), 3)) * rng.choice([-1, 1], (out.sum(), 3))
    naive = np.nanmedian(nees(err, C)) / CHI2_3_MEDIAN
    assert naive > 4.8  # a plain median is biased by the outliers ...
    assert fit_cov_scale(err, C) == pytest.approx(4.0, rel=0.1)  # ... the fit is not


@pytest.mark.parametrize("robust", ["cauchy", "huber", "gm"])
def test_an_inflated_fix_weighs_less_and_keeps_its_kernel_in_its_own_sigmas(robust: str):
    """Inflated 8x a fix's information falls 8x, and its robust kernel down-weights a residual
    as much as the plain fix's does: a 3-sigma outlier stays one."""
    from sibcl_fg.fusion.config import FixConfig
    from sibcl_fg.fusion.graph import fix_noise

    C = np.diag([0.04, 0.09, math.radians(0.5) ** 2])
    cfg = FixConfig()
    plain, inflated = fix_noise(C, cfg, robust), fix_noise(C, cfg, robust, inflation=8.0)
    for r in (np.array([0.1, 0.0, 0.0]), np.array([0.6, -0.3, 0.01]), np.array([3.0, 2.0, 0.1])):
        u1 = float(np.linalg.norm(plain.noise().whiten(r)))
        u8 = float(np.linalg.norm(inflated.noise().whiten(r)))
        assert u8 == pytest.approx(u1 / math.sqrt(8.0), rel=1e-9)
        assert inflated.robust().weight(u8) == pytest.approx(plain.robust().weight(u1), rel=1e-9)
    assert plain.robust().weight(10.0) < 0.5  # the kernel does act at 10 sigmas

"""Online (iSAM2) and batch (LM) fusion on simulated drives with drifting odometry and fixes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from sibcl_fg.fusion import FusionConfig, OnlineSmoother, smooth_batch, smooth_online, solve_batch
from sibcl_fg.fusion.config import FixConfig
from sibcl_fg.fusion.noise import position_sigma_m
from sibcl_fg.fusion.se2 import compose, dead_reckon, scale_twist
from sibcl_fg.fusion.simulate import (
    FixErrorModel,
    OdomDriftModel,
    curvy_path,
    draw_fixes,
    drift_odometry,
    position_errors_m,
    yaw_errors_rad,
)

DT_S = 0.1
PRIOR_COV = np.diag([1.0, 1.0, math.radians(5.0) ** 2])
DRIFT = OdomDriftModel(scale_error=0.01, yaw_bias_deg_per_m=0.01)  # 1 %, 1 deg per 100 m


@dataclass
class Drive:
    T_gt: np.ndarray
    odom: np.ndarray
    dt_s: np.ndarray
    fix: np.ndarray
    cov: np.ndarray
    outlier: np.ndarray


def make_drive(n: int, seed: int, outlier_frac: float) -> Drive:
    rng = np.random.default_rng(seed)
    T_gt = curvy_path(n, DT_S, speed_mps=8.0, seed=seed)
    odom = drift_odometry(T_gt, DRIFT, rng)
    model = FixErrorModel(sigma_lat_m=0.3, sigma_lon_m=0.3, sigma_yaw_deg=1.0)
    model.outlier_frac = outlier_frac
    fix, cov, outlier = draw_fixes(T_gt, model, rng)
    return Drive(T_gt, odom, np.full(n - 1, DT_S), fix, cov, outlier)


@pytest.fixture(scope="module")
def drive() -> Drive:
    """400 frames (320 m) of a curvy drive, 20 % gross outliers (5-30 m) among the fixes."""
    return make_drive(400, seed=1, outlier_frac=0.2)


@pytest.fixture(scope="module")
def online(drive: Drive):
    cfg = FusionConfig()
    failed = np.zeros(len(drive.T_gt), bool)
    return smooth_online(
        cfg, drive.T_gt[0], PRIOR_COV, drive.odom, drive.dt_s, drive.fix, drive.cov, failed
    )


def test_simulated_drive_is_curvy_and_outliers_are_gross(drive: Drive):
    assert abs(np.degrees(np.ptp(np.unwrap(drive.T_gt[:, 2])))) > 60
    e_fix = position_errors_m(drive.fix, drive.T_gt)
    assert e_fix[drive.outlier].min() >= 5.0 and 0.15 < drive.outlier.mean() < 0.25


def test_online_beats_fixes_and_rejects_outliers(drive: Drive, online):
    poses, covs, decisions = online
    e = position_errors_m(poses, drive.T_gt)
    e_fix = position_errors_m(drive.fix, drive.T_gt)
    assert np.median(e) < 0.25 and np.median(e) < 0.6 * np.median(e_fix[~drive.outlier])
    assert np.degrees(np.median(np.abs(yaw_errors_rad(poses, drive.T_gt)))) < 0.5
    used = np.array([d.used for d in decisions])
    assert (used & drive.outlier).sum() <= 0.02 * drive.outlier.sum()
    assert used[~drive.outlier].mean() > 0.95
    gated = [d for d in decisions if d.reason == "gate"]
    assert gated and all(d.mahalanobis2 > FusionConfig().fix.gate_chi2 for d in gated)
    assert np.all(np.linalg.eigvalsh(covs)[:, 0] > 0)


def test_batch_downweights_outliers_and_beats_online(drive: Drive, online):
    n = len(drive.T_gt)
    poses, covs = smooth_batch(
        FusionConfig(),
        drive.T_gt[0],
        PRIOR_COV,
        drive.odom,
        drive.dt_s,
        drive.fix,
        drive.cov,
        np.ones(n, bool),  # every fix, outliers included: the Cauchy kernel must cope
    )
    e = position_errors_m(poses, drive.T_gt)
    e_online = position_errors_m(online[0], drive.T_gt)
    assert np.median(e) < 0.25 and e.max() < 1.0
    assert np.median(e) <= np.median(e_online)
    # the smoothed covariance is tighter than one fix and roughly consistent with the errors
    sigma = position_sigma_m(covs)
    assert np.all(sigma > 0) and np.median(sigma) < 0.3
    assert 0.05 < np.median(e / sigma) < 3.0


def test_odometry_alone_drifts_more(drive: Drive, online):
    e_odom = position_errors_m(dead_reckon(drive.T_gt[0], drive.odom), drive.T_gt)
    e_online = position_errors_m(online[0], drive.T_gt)
    assert e_odom[-1] > 2.0 and e_odom.max() > 5 * e_online.max()


def test_prediction_covariance_is_the_propagated_marginal():
    # with no fix, iSAM2's marginal of the new node must equal the numpy propagation
    cfg = FusionConfig()
    sm = OnlineSmoother(cfg, np.array([1.0, 2.0, 0.4]), np.diag([0.5, 0.2, 0.01]))
    sm.correct(None, None)
    for delta in ([1.0, 0.1, 0.05], [2.0, -0.3, -0.2], [0.5, 0.0, 0.3]):
        T_prev, _ = sm.estimate()
        T_pred, C_pred = sm.predict(np.array(delta), DT_S)
        np.testing.assert_allclose(T_pred, compose(T_prev, np.array(delta)), atol=1e-12)
        assert sm.correct(None, None).reason == "no_fix"
        T_est, C_est = sm.estimate()
        np.testing.assert_allclose(T_est, T_pred, atol=1e-9)
        np.testing.assert_allclose(C_est, C_pred, rtol=1e-6, atol=1e-12)
    assert sm.trajectory().shape == (4, 3) and sm.graph.size() == 4


def test_outage_stays_continuous_and_recovers():
    d = make_drive(550, seed=2, outlier_frac=0.0)
    g0, g1 = 100, 400  # 30 s at 10 Hz without fixes
    fix = d.fix.copy()
    fix[g0:g1] = np.nan
    n = len(d.T_gt)
    cfg = FusionConfig()
    poses, _, decisions = smooth_online(
        cfg, d.T_gt[0], PRIOR_COV, d.odom, d.dt_s, fix, d.cov, np.zeros(n, bool)
    )
    assert all(dec.reason == "no_fix" for dec in decisions[g0:g1])
    step_gt = np.hypot(*np.diff(d.T_gt[:, :2], axis=0).T)
    step_on = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert np.abs(step_on - step_gt)[g0 : g1 - 1].max() < 0.1  # no jumps inside the gap
    e_on = position_errors_m(poses, d.T_gt)
    assert e_on[g1 - 1] > 1.0  # the drift was real ...
    assert e_on[g1 + 50 :].max() < 0.5  # ... and is gone 5 s after the fixes return
    batch, _ = smooth_batch(cfg, d.T_gt[0], PRIOR_COV, d.odom, d.dt_s, fix, d.cov, np.ones(n, bool))
    step_b = np.hypot(*np.diff(batch[:, :2], axis=0).T)
    assert np.abs(step_b - step_gt).max() < 0.1  # smooth everywhere, also at the gap ends
    e_b = position_errors_m(batch, d.T_gt)
    assert e_b[g0:g1].max() < 0.6 * e_on[g0:g1].max()


def test_missing_odometry_is_bridged_online():
    cfg = FusionConfig()
    sm = OnlineSmoother(cfg, np.zeros(3), np.diag([0.01, 0.01, 1e-4]))
    T0, _ = sm.predict(None, DT_S)  # nothing to bridge from yet: zero motion
    np.testing.assert_allclose(T0, 0.0, atol=1e-12)
    assert len(sm.decisions) == 1 and sm.decisions[0].reason == "no_fix"  # frame 0 flushed
    sm.correct(None, None)
    step = np.array([1.0, 0.0, 0.1])
    sm.predict(step, DT_S)
    sm.correct(None, None)
    T1, C1 = sm.estimate()
    T2, C2 = sm.predict(np.array([np.nan, 0.0, 0.0]), 2 * DT_S)  # twice as long: twice the twist
    np.testing.assert_allclose(T2, compose(T1, scale_twist(step, 2.0)), atol=1e-9)
    var_added = np.trace(C2[:2, :2]) - np.trace(C1[:2, :2])
    assert var_added > 0.95 * 2 * 2.0**2  # the wide cv_sigma_xy_m = 2 m on both axes
    sm.correct(None, None)
    sm.predict(None, DT_S)
    sm.correct(None, None)
    assert sm.n_bridged == 3
    with pytest.raises(RuntimeError):
        sm.predict(step, DT_S)
        sm.predict(step, DT_S)


def test_missing_odometry_is_bridged_in_batch():
    d = make_drive(200, seed=3, outlier_frac=0.0)
    odom = d.odom.copy()
    odom[[20, 21, 22, 90, 150]] = np.nan
    n = len(d.T_gt)
    cfg = FusionConfig()
    poses, _ = smooth_batch(cfg, d.T_gt[0], PRIOR_COV, odom, d.dt_s, d.fix, d.cov, np.ones(n, bool))
    assert np.median(position_errors_m(poses, d.T_gt)) < 0.25
    online, _, _ = smooth_online(
        cfg, d.T_gt[0], PRIOR_COV, odom, d.dt_s, d.fix, d.cov, np.zeros(n, bool)
    )
    assert position_errors_m(online, d.T_gt).max() < 1.0
    # without fixes the bridge carries the last velocity: no stop, no jump
    none = np.full_like(d.fix, np.nan)
    dr, _ = smooth_batch(cfg, d.T_gt[0], PRIOR_COV, odom, d.dt_s, none, d.cov, np.zeros(n, bool))
    step = np.hypot(*np.diff(dr[:, :2], axis=0).T)
    assert np.abs(step - 0.8).max() < 0.05


def test_fix_rejection_reasons():
    cfg = FusionConfig()
    C_fix = np.diag([0.09, 0.09, math.radians(1.0) ** 2])
    sm = OnlineSmoother(cfg, np.zeros(3), np.diag([0.04, 0.04, 1e-4]))
    assert sm.correct(np.zeros(3), C_fix).reason == "used"
    cases = [
        ((None, None, False), "no_fix"),
        ((np.array([1.0, 0.0, 0.0]), C_fix, True), "failed"),
        ((np.array([np.nan, 0.0, 0.0]), C_fix, False), "non_finite"),
        ((np.array([1.0, 0.0, 0.0]), np.full((3, 3), np.inf), False), "non_finite"),
        ((np.array([1.0, 0.0, 0.0]), np.diag([100.0, 100.0, 0.01]), False), "cov_too_large"),
        ((np.array([30.0, 0.0, 0.0]), C_fix, False), "gate"),
    ]
    for (pose, cov, failed), reason in cases:
        sm.predict(np.array([1.0, 0.0, 0.0]), DT_S)
        dec = sm.correct(pose, cov, failed=failed)
        assert (dec.reason, dec.used) == (reason, False)
        assert math.isnan(dec.mahalanobis2) == (reason != "gate")
    sm.predict(np.array([1.0, 0.0, 0.0]), DT_S)
    dec = sm.correct(np.array([7.05, 0.02, 0.0]), C_fix)
    assert dec.used and dec.mahalanobis2 < 1.0
    assert [d.reason for d in sm.decisions][-1] == "used" and len(sm.decisions) == 8


def test_no_gate_while_the_prediction_is_vague():
    # a prior of 100 m sigma (initialisation): a fix 40 m away is taken, not gated
    sm = OnlineSmoother(FusionConfig(), np.zeros(3), np.diag([1e4, 1e4, 1.0]))
    dec = sm.correct(np.array([40.0, -10.0, 0.2]), np.diag([0.25, 0.25, 1e-3]))
    assert dec.used and dec.reason == "used"
    T, C = sm.estimate()
    assert np.hypot(T[0] - 40.0, T[1] + 10.0) < 1.0 and position_sigma_m(C) < 1.0


def test_bad_inputs_raise():
    cfg = FusionConfig()
    p, c = np.zeros(3), np.eye(3)
    one = (np.zeros((0, 3)), np.zeros(0), np.zeros((1, 3)), np.zeros((1, 3, 3)))
    with pytest.raises(ValueError, match="at least 2 frames"):
        smooth_batch(cfg, p, c, *one, np.ones(1, bool))
    with pytest.raises(ValueError, match="at least 2 frames"):
        smooth_online(cfg, p, c, *one, np.zeros(1, bool))
    n = 5
    args = [np.zeros((n - 1, 3)), np.full(n - 1, DT_S), np.zeros((n, 3)), np.tile(c, (n, 1, 1))]
    bad = list(args)
    bad[0] = np.zeros((n, 3))
    with pytest.raises(ValueError, match=r"deltas must have shape \(4, 3\)"):
        smooth_batch(cfg, p, c, *bad, np.ones(n, bool))
    with pytest.raises(ValueError, match="use_fix"):
        smooth_batch(cfg, p, c, *args, np.ones(n + 1, bool))
    with pytest.raises(ValueError, match="initial"):
        smooth_batch(cfg, p, c, *args, np.ones(n, bool), initial=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="prior_cov_world"):
        OnlineSmoother(cfg, p, np.eye(2))
    cfg.fix.robust = "tukey"
    with pytest.raises(ValueError, match="robust"):
        OnlineSmoother(cfg, p, c)


def test_lost_estimate_relocalizes_after_a_run_of_gated_fixes():
    # a confident but wrong start (15 m off, 0.2 m sigma) and good fixes at the truth: the gate
    # rejects them until gate_reset_after in a row, then one re-localizes the estimate
    d = make_drive(120, seed=3, outlier_frac=0.0)
    start = d.T_gt[0] + np.array([15.0, 0.0, 0.0])
    cfg = FusionConfig()
    cfg.fix.gate_reset_after = 20
    failed = np.zeros(len(d.T_gt), bool)
    est, _, dec = smooth_online(
        cfg, start, np.diag([0.04, 0.04, 1e-4]), d.odom, d.dt_s, d.fix, d.cov, failed
    )
    reasons = [x.reason for x in dec]
    assert reasons[:20] == ["gate"] * 20 and reasons[20:37] == ["used"] * 17
    assert reasons[20:].count("used") > 0.9 * 100
    err = position_errors_m(est, d.T_gt)
    assert err[:20].min() > 10.0 and err[35] < 1.5 and np.median(err[60:]) < 0.5
    # without the rule the estimate stays lost
    cfg.fix.gate_reset_after = 0
    est0, _, dec0 = smooth_online(
        cfg, start, np.diag([0.04, 0.04, 1e-4]), d.odom, d.dt_s, d.fix, d.cov, failed
    )
    assert all(x.reason == "gate" for x in dec0) and position_errors_m(est0, d.T_gt).min() > 10.0


def test_low_quality_fixes_are_rejected_before_the_gate():
    cfg = FusionConfig()
    cfg.fix.min_quality = 0.5
    sm = OnlineSmoother(cfg, np.zeros(3), np.diag([1.0, 1.0, 0.01]))
    cov = np.diag([0.1, 0.1, 0.001])
    assert sm.correct(np.zeros(3), cov, quality=0.2).reason == "low_quality"
    sm.predict(np.array([1.0, 0.0, 0.0]), DT_S)
    assert sm.correct(np.array([1.0, 0.0, 0.0]), cov, quality=0.9).used
    sm.predict(np.array([1.0, 0.0, 0.0]), DT_S)
    assert sm.correct(np.array([2.0, 0.0, 0.0]), cov, quality=float("nan")).reason == "low_quality"
    # without a threshold the score is not read (NaN = no score)
    sm2 = OnlineSmoother(FusionConfig(), np.zeros(3), np.diag([1.0, 1.0, 0.01]))
    assert sm2.correct(np.zeros(3), cov, quality=float("nan")).used


def _correlated_fix_drive(n: int = 300, seed: int = 3, tau_frames: float = 25.0) -> Drive:
    """A drive with good odometry and fixes whose errors wander slowly (an AR(1) walk of
    0.4 m sigma correlated over ``tau_frames``), each reported with a 0.4 m covariance."""
    rng = np.random.default_rng(seed)
    T_gt = curvy_path(n, DT_S, speed_mps=8.0, seed=seed)
    odom = drift_odometry(T_gt, OdomDriftModel(), rng)
    a = math.exp(-1.0 / tau_frames)
    e = np.zeros((n, 2))
    e[0] = rng.normal(0.0, 0.4, 2)
    for k in range(1, n):
        e[k] = a * e[k - 1] + rng.normal(0.0, 0.4 * math.sqrt(1 - a * a), 2)
    fix = T_gt.copy()
    fix[:, :2] += e
    fix[:, 2] += rng.normal(0.0, math.radians(0.5), n)
    cov = np.broadcast_to(np.diag([0.16, 0.16, math.radians(0.5) ** 2]), (n, 3, 3)).copy()
    return Drive(T_gt, odom, np.full(n - 1, DT_S), fix, cov, np.zeros(n, bool))


def test_factor_inflation_averages_correlated_fix_errors():
    """Fix errors shared by neighbouring frames (correlated over ~10 frames): counted as
    independent factors the batch follows them; with their covariance inflated the odometry
    averages them over a longer stretch, and the error falls on every drive."""
    errs = []
    for seed in (3, 4, 5, 6):
        d = _correlated_fix_drive(seed=seed, tau_frames=10.0)
        e = []
        for s in (1.0, 4.0):
            cfg = FusionConfig()
            cfg.fix.factor_inflation = s
            poses, _ = smooth_batch(cfg, d.T_gt[0], PRIOR_COV, d.odom, d.dt_s, d.fix, d.cov,
                                    np.ones(len(d.T_gt), bool))  # fmt: skip
            e.append(float(np.median(position_errors_m(poses, d.T_gt))))
        assert e[0] < 0.8 * float(np.median(position_errors_m(d.fix, d.T_gt)))
        errs.append(e)
    ratio = np.array([b / a for a, b in errs])
    assert np.all(ratio < 0.97) and ratio.mean() < 0.93, errs


def test_factor_inflation_leaves_the_online_gate_alone():
    """Online, the inflation weighs the factors only: the gate's Mahalanobis distance keeps
    the fix's plain covariance (0.4 m sigma; inflated 4x it would shrink the distances ~3x)."""
    d = _correlated_fix_drive(n=120, seed=3, tau_frames=10.0)
    m2 = []
    for s in (1.0, 4.0):
        cfg = FusionConfig()
        cfg.fix.factor_inflation = s
        _, _, decisions = smooth_online(cfg, d.T_gt[0], PRIOR_COV, d.odom, d.dt_s, d.fix, d.cov,
                                        np.zeros(len(d.T_gt), bool))  # fmt: skip
        assert all(x.used for x in decisions)
        m2.append(np.array([x.mahalanobis2 for x in decisions[20:]]))
    ratio = np.median(m2[1] / m2[0])
    assert 0.7 < ratio < 1.3, ratio


def test_online_factor_inflation_sets_the_online_pass_apart():
    """online_factor_inflation weighs the online pass's factors alone: online, F = 8 with it at
    1 is F = 1; unset, the online pass takes factor_inflation; the batch never reads it."""
    d = _correlated_fix_drive(n=80, seed=4, tau_frames=10.0)
    failed, use = np.zeros(len(d.T_gt), bool), np.ones(len(d.T_gt), bool)

    def cfg_with(**fix) -> FusionConfig:
        return FusionConfig(fix=FixConfig(**fix))

    def online(**fix):
        return smooth_online(cfg_with(**fix), d.T_gt[0], PRIOR_COV, d.odom, d.dt_s, d.fix,
                             d.cov, failed)[0]  # fmt: skip

    def batch(**fix):
        return solve_batch(cfg_with(**fix), d.T_gt[0], PRIOR_COV, d.odom, d.dt_s, d.fix, d.cov,
                           use).poses  # fmt: skip

    plain, inflated = online(factor_inflation=1.0), online(factor_inflation=8.0)
    assert np.abs(inflated - plain).max() > 1e-3  # the inflation does act online
    np.testing.assert_allclose(online(factor_inflation=8.0, online_factor_inflation=1.0), plain)
    np.testing.assert_allclose(online(factor_inflation=1.0, online_factor_inflation=8.0), inflated)
    np.testing.assert_allclose(batch(factor_inflation=8.0, online_factor_inflation=1.0),
                               batch(factor_inflation=8.0))  # fmt: skip


@pytest.mark.parametrize("key", ["factor_inflation", "online_factor_inflation"])
def test_factor_inflation_is_range_checked(key):
    from sibcl_fg.config import ConfigError, from_dict

    with pytest.raises(ConfigError, match=key):
        from_dict(FusionConfig, {"fix": {key: 0.5}})

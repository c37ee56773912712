"""Alternative fixes (max-mixture by alternation), re-localization by consensus, and the
never-worse fallback to odometry, on simulated drives."""

from __future__ import annotations

import logging
import math
import re

import numpy as np
import pytest

from sibcl_fg.config import ConfigError, from_dict
from sibcl_fg.fusion import FusionConfig, OnlineSmoother, smooth_online, solve_batch
from sibcl_fg.fusion.se2 import dead_reckon
from sibcl_fg.fusion.simulate import (
    FixErrorModel,
    OdomDriftModel,
    curvy_path,
    draw_fixes,
    drift_odometry,
    position_errors_m,
)

DT_S = 0.1
PRIOR_COV = np.diag([1.0, 1.0, math.radians(5.0) ** 2])
# the localizer's batch prior: the paper's +-10 m / +-30 deg box at frame 0 (prior_box_covariance)
BOX_PRIOR_COV = np.diag([100.0 / 3, 100.0 / 3, math.radians(30.0) ** 2 / 3])
N = 300


def _drive(seed: int):
    rng = np.random.default_rng(seed)
    T_gt = curvy_path(N, DT_S, speed_mps=8.0, seed=seed)
    odom = drift_odometry(T_gt, OdomDriftModel(scale_error=0.01, yaw_bias_deg_per_m=0.01), rng)
    fix, cov, _ = draw_fixes(T_gt, FixErrorModel(0.3, 0.3, 1.0), rng)
    return rng, T_gt, odom, fix, cov


def _swap_half(rng, fix, cov):
    """An aliased stretch: on frames 90-240 the first fix is a repeated block 10 m away, the
    same offset all along (so the wrong fixes agree with each other), and the right fix is the
    alternative; elsewhere the alternative is that wrong one."""
    n = len(fix)
    wrong = fix.copy()
    wrong[:, :2] += np.array([8.0, 6.0])
    swapped = (np.arange(n) >= 90) & (np.arange(n) < 240)
    first = np.where(swapped[:, None], wrong, fix)
    alt = np.where(swapped[:, None], fix, wrong)[:, None]
    return first, alt, np.broadcast_to(cov[:, None], (n, 1, 3, 3)).copy(), swapped


def test_batch_chooses_the_alternative_that_fits_the_odometry():
    rng, T_gt, odom, fix, cov = _drive(4)
    first, alt, alt_cov, swapped = _swap_half(rng, fix, cov)
    cfg = FusionConfig()
    use = np.ones(N, bool)
    args = (cfg, T_gt[0], PRIOR_COV, odom, np.full(N - 1, DT_S), first, cov, use)
    without = solve_batch(*args)
    res = solve_batch(*args, alternatives=(alt, alt_cov))
    # the right candidate wherever one is offered: the alternative on the swapped frames
    assert res.rounds >= 1 and not res.fallback
    assert np.mean(res.hypothesis == swapped.astype(int)) > 0.97
    err = position_errors_m(res.poses, T_gt)
    err0 = position_errors_m(without.poses, T_gt)
    assert np.median(err) < 0.2 < np.median(err0)
    # max_rounds 0: the first fixes only, as without alternatives
    cfg0 = from_dict(FusionConfig, {"hypotheses": {"max_rounds": 0}})
    res0 = solve_batch(cfg0, *args[1:], alternatives=(alt, alt_cov))
    np.testing.assert_allclose(res0.poses, without.poses, atol=1e-9)


def test_online_uses_the_candidate_nearest_the_prediction():
    cfg = FusionConfig()
    sm = OnlineSmoother(cfg, np.zeros(3), np.diag([0.04, 0.04, 1e-3]))
    cov = np.diag([0.09, 0.09, 1e-3])
    far = np.array([12.0, 3.0, 0.0])
    dec = sm.correct(far, cov, alternatives=(np.array([[0.1, -0.1, 0.0]]), cov[None]))
    assert dec.used and dec.hypothesis == 1
    assert np.hypot(*sm.estimate()[0][:2]) < 0.2
    # a vague prediction (frame 0's +-10 m box) rules no mode out: the search's best mode is
    # used, not the alternative that happens to lie nearer the prior's centre
    box = np.diag([33.0, 33.0, math.radians(17.0) ** 2])
    sm = OnlineSmoother(cfg, np.zeros(3), box)
    best, alt = np.array([6.0, -4.0, 0.05]), np.array([[1.0, 1.0, 0.0]])
    dec = sm.correct(best, cov, alternatives=(alt, cov[None]))
    assert dec.used and dec.hypothesis == 0
    np.testing.assert_allclose(sm.estimate()[0][:2], best[:2], atol=0.1)


def test_online_weighs_candidates_by_their_search_logits_with_logit_weight():
    """Two candidates inside the gate, the alternative nearer the prediction: by default the
    nearer is used; with ``hypotheses.logit_weight`` 1 the first fix, whose search logit is
    4 higher, wins while its extra Mahalanobis^2 / 2 is smaller than that, and loses beyond;
    no logits (or a wrong count) is the default rule."""
    cov = np.diag([0.09, 0.09, 1e-3])
    first, alt = np.array([1.0, 0.0, 0.0]), np.array([[0.1, 0.0, 0.0]])

    def chosen(logit_weight: float, logits, first_east_m: float = 1.0) -> int:
        cfg = from_dict(FusionConfig, {"hypotheses": {"logit_weight": logit_weight}})
        sm = OnlineSmoother(cfg, np.zeros(3), np.diag([0.04, 0.04, 1e-3]))
        f = first.copy()
        f[0] = first_east_m
        dec = sm.correct(f, cov, alternatives=(alt, cov[None]), logits=logits)
        assert dec.used
        return dec.hypothesis

    assert chosen(0.0, np.array([30.0, 26.0])) == 1
    assert chosen(1.0, np.array([30.0, 26.0])) == 0  # m2 7.7 vs 0.08: 4 - 3.8 > 0
    assert chosen(1.0, np.array([30.0, 26.0]), first_east_m=1.2) == 1  # m2 11.1: 4 < 5.5
    assert chosen(1.0, np.array([26.0, 30.0])) == 1
    assert chosen(1.0, None) == 1 and chosen(1.0, np.array([30.0])) == 1
    assert chosen(1.0, np.array([np.nan, 30.0])) == 1  # no logit: the weakest mode
    with pytest.raises(ConfigError, match="logit_weight"):
        from_dict(FusionConfig, {"hypotheses": {"logit_weight": -1}})


def test_relocalization_needs_fixes_that_agree():
    # confidently wrong start; fixes are random (no two agree): the estimate stays gated
    # instead of jumping to one of them; consistent fixes do re-localize it
    rng, T_gt, odom, fix, cov = _drive(5)
    cfg = from_dict(FusionConfig, {"fix": {"gate_reset_after": 20}})
    start = T_gt[0] + np.array([15.0, 0.0, 0.0])
    C0 = np.diag([0.04, 0.04, 1e-4])
    junk = T_gt.copy()
    junk[:, :2] += rng.uniform(-40, 40, (N, 2))
    failed = np.zeros(N, bool)
    _, _, dec = smooth_online(cfg, start, C0, odom, np.full(N - 1, DT_S), junk, cov, failed)
    assert sum(d.used for d in dec) <= 3  # at most a chance agreement
    est, _, dec = smooth_online(cfg, start, C0, odom, np.full(N - 1, DT_S), fix, cov, failed)
    assert dec[20].used and np.median(position_errors_m(est[60:], T_gt[60:])) < 0.5
    # support 0 is the old rule: the first fix after the run re-localizes
    cfg0 = from_dict(FusionConfig, {"fix": {"gate_reset_after": 20},
                                    "hypotheses": {"relocalize_min_support": 0}})  # fmt: skip
    _, _, dec0 = smooth_online(cfg0, start, C0, odom, np.full(N - 1, DT_S), junk, cov, failed)
    assert dec0[20].used


def test_fallback_to_odometry_when_fixes_disagree():
    rng, T_gt, odom, fix, cov = _drive(6)
    cfg = from_dict(FusionConfig, {"fallback": {"enabled": True}})
    dt = np.full(N - 1, DT_S)
    use = np.ones(N, bool)
    junk = T_gt.copy()
    junk[:, :2] += rng.uniform(-30, 30, (N, 2))
    res = solve_batch(cfg, T_gt[0], PRIOR_COV, odom, dt, junk, cov, use)
    assert res.fallback and res.n_fixes == 0
    np.testing.assert_allclose(res.poses, dead_reckon(T_gt[0], odom), atol=1e-6)
    good = solve_batch(cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, use)
    assert not good.fallback and good.inlier.mean() > 0.95
    assert np.median(position_errors_m(good.poses, T_gt)) < 0.2


@pytest.mark.parametrize(
    "section, key, value",
    [("hypotheses", "max_rounds", -1), ("hypotheses", "relocalize_radius_m", 0.0),
     ("fallback", "min_inlier_fraction", 1.5), ("fallback", "inlier_chi2", -1.0),
     ("map_bias", "jump_close_m", 0.0), ("map_bias", "jump_max_m", 0.5),
     ("map_bias", "jump_z", -1.0), ("map_bias", "jump_close_per_m", 0.5),
     ("map_bias", "jump_close_max_m", 0.1), ("map_bias", "region_max_m", 0.0)],
)  # fmt: skip
def test_bad_settings_name_their_key(section, key, value):
    with pytest.raises(ConfigError, match=f"{section}.{key}"):
        from_dict(FusionConfig, {section: {key: value}})


def _shifted_region(seed: int, shift_m: tuple[float, float] | None):
    """600 frames (480 m); fixes of frames 250-450 (20 s) come from a map region shifted by
    ``shift_m`` (east, north)."""
    rng = np.random.default_rng(seed)
    n = 600
    T_gt = curvy_path(n, DT_S, speed_mps=8.0, seed=seed)
    odom = drift_odometry(T_gt, OdomDriftModel(scale_error=0.01, yaw_bias_deg_per_m=0.01), rng)
    fix, cov, _ = draw_fixes(T_gt, FixErrorModel(0.3, 0.3, 1.0), rng)
    region = (np.arange(n) >= 250) & (np.arange(n) < 450)
    if shift_m is not None:
        fix[region, :2] += np.asarray(shift_m)
    return T_gt, odom, fix, cov, region


@pytest.mark.parametrize("shift_m", [(2.0, 0.0), (-1.2, 1.6)])
def test_map_bias_absorbs_a_shifted_region(shift_m):
    T_gt, odom, fix, cov, region = _shifted_region(3, shift_m)
    n = len(T_gt)
    args = (T_gt[0], PRIOR_COV, odom, np.full(n - 1, DT_S), fix, cov, np.ones(n, bool))
    plain = solve_batch(from_dict(FusionConfig, {"map_bias": {"enabled": False}}), *args)
    biased = solve_batch(FusionConfig(), *args)  # map bias on by default
    err0 = position_errors_m(plain.poses, T_gt)
    err = position_errors_m(biased.poses, T_gt)
    assert plain.map_offset is None and np.median(err0[region]) > 1.5  # dragged by the map
    assert np.median(err[region]) < 0.5 and np.median(err[~region]) < 0.2
    inside = np.median(biased.map_offset[region], 0)
    assert np.hypot(*(inside - shift_m)) < 0.6 and np.abs(biased.map_offset[:200]).max() < 0.3
    from sibcl_fg.fusion.map_bias import offset_regions

    (first, last, offset), *more = offset_regions(biased.map_offset)
    assert not more and abs(first - 250) <= 5 and abs(last - 449) <= 5
    assert np.hypot(*(offset - shift_m)) < 0.6


def test_map_bias_finds_the_region_from_a_start_that_followed_it():
    """The closed loop's case: the batch starts from the online estimates, which followed the
    shifted fixes (here: the fixes themselves, smoothed by nothing). The jumps are looked for
    in fix minus dead reckoning, not minus that start, so the region is still absorbed."""
    T_gt, odom, fix, cov, region = _shifted_region(3, (2.0, 0.0))
    n = len(T_gt)
    args = (T_gt[0], PRIOR_COV, odom, np.full(n - 1, DT_S), fix, cov, np.ones(n, bool))
    cfg = from_dict(FusionConfig, {"map_bias": {"enabled": True}})
    res = solve_batch(cfg, *args, initial=fix.copy())
    err = position_errors_m(res.poses, T_gt)
    assert np.median(err[region]) < 0.5 and np.median(err[~region]) < 0.2
    assert np.hypot(*(np.median(res.map_offset[region], 0) - [2.0, 0.0])) < 0.6


def test_map_bias_costs_little_on_a_right_map():
    T_gt, odom, fix, cov, _ = _shifted_region(8, None)
    n = len(T_gt)
    args = (T_gt[0], PRIOR_COV, odom, np.full(n - 1, DT_S), fix, cov, np.ones(n, bool))
    off = solve_batch(from_dict(FusionConfig, {"map_bias": {"enabled": False}}), *args)
    res = solve_batch(from_dict(FusionConfig, {"map_bias": {"enabled": True}}), *args)
    # no closed region on a right map: the plain batch, to the bit, offsets all zero
    assert off.map_offset is None and not np.abs(res.map_offset).any()
    np.testing.assert_array_equal(res.poses, off.poses)
    assert np.median(position_errors_m(res.poses, T_gt)) < 0.15


def test_jumps_are_found_on_drift_and_noise():
    from sibcl_fg.fusion.config import MapBiasConfig
    from sibcl_fg.fusion.map_bias import find_jumps

    rng = np.random.default_rng(0)
    n = 500
    drift = np.stack([np.linspace(0, 6, n) ** 1.5, np.linspace(0, -4, n)], -1)  # m, smooth
    r = drift + rng.normal(0, 0.3, (n, 2))
    r[rng.random(n) < 0.1] += rng.uniform(-20, 20, (1, 2))  # gross outliers
    cfg = MapBiasConfig(enabled=True)
    frames, _ = find_jumps(cfg, r, np.zeros((n, 2)), np.ones(n, bool))
    assert len(frames) == 0
    r[200:320] += [1.5, -1.5]
    frames, steps = find_jumps(cfg, r, np.zeros((n, 2)), np.ones(n, bool))
    assert len(frames) == 2 and abs(frames[0] - 200) <= 4 and abs(frames[1] - 320) <= 4
    np.testing.assert_allclose(steps, [[1.5, -1.5], [-1.5, 1.5]], atol=0.4)


@pytest.mark.parametrize(
    "steps, closed",
    [([[2.0, 0.0], [-2.0, 0.1]], [True, True]),  # a region: in and out
     ([[2.0, 0.0]], [False]),  # a step nothing takes back
     ([[-0.8, 0.0], [-2.8, 0.2]], [False, False]),  # the rural wrong start's two steps
     ([[1.5, 0.0], [2.0, 0.0], [-3.4, 0.0]], [True, True, True]),  # a region in a region
     ([[3.0, 0.0], [1.5, 1.5], [-1.4, -1.6]], [False, True, True])],  # a glitch, then a region
)  # fmt: skip
def test_closed_regions(steps, closed):
    from sibcl_fg.fusion.config import MapBiasConfig
    from sibcl_fg.fusion.map_bias import closed_regions

    assert closed_regions(np.array(steps), MapBiasConfig(jump_close_m=0.5)).tolist() == closed


def test_a_region_closes_within_the_drift_of_its_length():
    """The levels before and after a region differ by what dead reckoning drifted while the
    drive crossed it (the validation downtown 212: 1.1 m over 168 m)."""
    from sibcl_fg.fusion.config import MapBiasConfig
    from sibcl_fg.fusion.map_bias import closed_regions

    cfg = MapBiasConfig(jump_close_m=0.5, jump_close_per_m=0.005)
    steps = np.array([[0.3, 2.1], [-1.4, -2.4]])  # sum 1.14 m
    assert not closed_regions(steps, cfg).any()
    assert closed_regions(steps, cfg, np.array([20.0, 188.0])).all()  # 0.5 + 0.84 m
    assert not closed_regions(steps, cfg, np.array([20.0, 50.0])).any()  # 0.65 m


def _glitch_and_wrong_start(seed: int):
    """A right map with the two things that step fix minus dead reckoning without a map edge:
    the odometry over-measures one step by 1.5 m (frame 400; dead reckoning stays off for the
    rest of the drive) and the first 80 fixes lock onto a mode 3.5 m along the road."""
    T_gt, odom, fix, cov, _ = _shifted_region(seed, None)
    odom[399, 0] += 1.5
    yaw = T_gt[:80, 2]
    fix[:80, :2] += 3.5 * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return T_gt, odom, fix, cov


def test_map_bias_leaves_steps_that_are_not_a_region_to_the_fixes():
    """Neither an odometry glitch nor a wrong start is a region of the map (nothing takes the
    step back): the map bias keeps no jump and gives what the batch without it gives; a
    jump accepted there would hold the wrong start's fixes as the right map and shift the
    rest of the drive."""
    from sibcl_fg.fusion.batch import fix_aligned_start
    from sibcl_fg.fusion.config import MapBiasConfig
    from sibcl_fg.fusion.map_bias import find_jumps

    T_gt, odom, fix, cov = _glitch_and_wrong_start(4)
    n = len(T_gt)
    dead = dead_reckon(T_gt[0], odom)
    ref = fix_aligned_start(dead, fix, np.ones(n, bool))
    cfg = MapBiasConfig(enabled=True)
    frames, _ = find_jumps(cfg, fix[:, :2], ref[:, :2], np.ones(n, bool))
    assert len(frames) == 0
    # the steps are there: any two close when nothing needs to come back (the wrong start's
    # end at frame 80 among them; the glitch is left alone, an odd one out)
    loose = MapBiasConfig(enabled=True, jump_close_m=100.0, jump_close_max_m=100.0)
    frames, _ = find_jumps(loose, fix[:, :2], ref[:, :2], np.ones(n, bool))
    assert len(frames) == 2 and np.abs(frames - 80).min() <= 4
    args = (T_gt[0], BOX_PRIOR_COV, odom, np.full(n - 1, DT_S), fix, cov, np.ones(n, bool))
    off = from_dict(FusionConfig, {"map_bias": {"enabled": False}})
    plain = position_errors_m(solve_batch(off, *args).poses, T_gt)
    on = from_dict(FusionConfig, {"map_bias": {"enabled": True}})
    biased = position_errors_m(solve_batch(on, *args).poses, T_gt)
    assert np.median(biased) < max(1.1 * np.median(plain), np.median(plain) + 0.02)
    assert np.median(biased[80:]) < 0.3


def test_map_bias_finds_no_region_in_noisy_fixes():
    """Fixes of 1.5 m noise and 10 % gross outliers on a 1500-frame drive (the KITTI fusion
    benchmark's model): chance steps of 1-2 m between window medians are everywhere and the
    drift allowance of a long drive would close them into regions; steps must exceed their
    noise, so none is kept and the batch is the plain one."""
    rng = np.random.default_rng(11)
    n = 1500
    T_gt = curvy_path(n, DT_S, speed_mps=8.0, seed=11)
    odom = drift_odometry(T_gt, OdomDriftModel(scale_error=0.005, yaw_bias_deg_per_m=0.002), rng)
    fix, cov, _ = draw_fixes(T_gt, FixErrorModel(1.5, 1.5, 3.0, outlier_frac=0.1), rng)
    args = (T_gt[0], PRIOR_COV, odom, np.full(n - 1, DT_S), fix, cov, np.ones(n, bool))
    off = solve_batch(from_dict(FusionConfig, {"map_bias": {"enabled": False}}), *args)
    on = solve_batch(FusionConfig(), *args)
    assert not np.abs(on.map_offset).any()
    np.testing.assert_array_equal(on.poses, off.poses)
    # the noise floor and the closure's caps hold them back: without them the same fixes
    # make regions
    from sibcl_fg.fusion.batch import fix_aligned_start
    from sibcl_fg.fusion.config import MapBiasConfig
    from sibcl_fg.fusion.map_bias import find_jumps

    bare = MapBiasConfig(jump_z=0.0, jump_close_max_m=100.0, region_max_m=1e4)
    ref = fix_aligned_start(dead_reckon(T_gt[0], odom), fix, np.ones(n, bool))
    frames, _ = find_jumps(bare, fix[:, :2], ref[:, :2], np.ones(n, bool),
                           np.arange(n) * 0.8)  # fmt: skip
    assert len(frames) >= 2
    frames, _ = find_jumps(MapBiasConfig(), fix[:, :2], ref[:, :2], np.ones(n, bool),
                           np.arange(n) * 0.8)  # fmt: skip
    assert len(frames) == 0


def test_batch_recovers_from_an_online_start_locked_onto_wrong_fixes():
    """The suburb failure: the prior and the first 40 fixes agree on a place 6 m off and the
    online pass locked onto it (its estimate is the batch's start); the right fixes that
    follow disagree with that start by ~17 sigma. The batch, given every fix, finds the
    drive they and the odometry agree on; the start aligned to the fixes is near it."""
    from sibcl_fg.fusion.batch import fix_aligned_start

    rng, T_gt, odom, fix, cov = _drive(7)
    cfg = FusionConfig()
    dt = np.full(N - 1, DT_S)
    shift = np.array([5.0, 3.0])
    prior = T_gt[0].copy()
    prior[:2] += shift
    wrong = fix.copy()
    wrong[:40, :2] += shift
    online = dead_reckon(prior, odom)  # locked: the shifted drive
    use = np.ones(N, bool)
    start = fix_aligned_start(dead_reckon(prior, odom), wrong, use)
    assert np.median(position_errors_m(start, T_gt)) < 1.0
    assert np.median(position_errors_m(online, T_gt)) > 4.0
    res = solve_batch(cfg, prior, PRIOR_COV, odom, dt, wrong, cov, use, initial=online)
    assert np.median(position_errors_m(res.poses, T_gt)) < 0.3
    assert not res.fallback and res.inlier[40:].mean() > 0.9
    # too few fixes to align: the given start alone, no error
    few = np.zeros(N, bool)
    few[[10, 20]] = True
    assert fix_aligned_start(online, wrong, few) is None
    res = solve_batch(cfg, prior, PRIOR_COV, odom, dt, wrong, cov, few, initial=online)
    assert np.isfinite(res.poses).all()


def test_the_first_fix_waits_for_agreeing_fixes():
    """fix.confirm_first: a wild first fix (9 m and 25 deg off, confident) anchors the loop
    without it; with 3 it is held back as unconfirmed, the right fixes that follow confirm
    each other, and the drive starts from them."""
    rng, T_gt, odom, fix, cov = _drive(8)
    prior_cov = np.diag([30.0, 30.0, math.radians(17.0) ** 2])  # the paper's prior box
    wild = fix.copy()
    wild[0] += np.array([9.0, 0.0, math.radians(25.0)])
    failed = np.zeros(N, bool)
    dt = np.full(N - 1, DT_S)
    plain = smooth_online(FusionConfig(), T_gt[0], prior_cov, odom, dt, wild, cov, failed)
    cfg = from_dict(FusionConfig, {"fix": {"confirm_first": 3}})
    est, _, dec = smooth_online(cfg, T_gt[0], prior_cov, odom, dt, wild, cov, failed)
    assert [d.reason for d in dec[:4]] == ["unconfirmed"] * 4 and dec[4].used
    assert plain[2][0].used  # without confirmation the wild fix is taken
    e_plain = position_errors_m(plain[0][:40], T_gt[:40])
    e_conf = position_errors_m(est[5:40], T_gt[5:40])
    assert np.median(e_conf) < 0.5 and np.median(e_plain) > np.median(e_conf)
    with pytest.raises(ConfigError, match="confirm_first"):
        from_dict(FusionConfig, {"fix": {"confirm_first": -1}})


def _rigidly_moved(T: np.ndarray, yaw_deg: float, shift_m: tuple[float, float]) -> np.ndarray:
    """Poses ``T`` (N, 3) rotated by ``yaw_deg`` about the first and shifted: a drive that
    fits the same odometry."""
    a = math.radians(yaw_deg)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    out = T.copy()
    out[:, :2] = (T[:, :2] - T[0, :2]) @ R.T + T[0, :2] + np.asarray(shift_m)
    out[:, 2] = T[:, 2] + a
    return out


def _anchors(rng, T_gt, cov, every=10, outliers=0.3):
    """Anchor fixes every ``every`` frames: the truth with 0.5 m noise, ``outliers`` of them
    moved 10-20 m in a random direction (covariances kept: the batch must notice)."""
    n = len(T_gt)
    pose = np.full((n, 3), np.nan)
    idx = np.arange(0, n, every)
    pose[idx] = T_gt[idx] + rng.normal(0, [0.5, 0.5, 0.01], (len(idx), 3))
    bad = idx[rng.uniform(size=len(idx)) < outliers]
    r, phi = rng.uniform(10, 20, len(bad)), rng.uniform(0, 2 * math.pi, len(bad))
    pose[bad, :2] += np.stack([r * np.cos(phi), r * np.sin(phi)], 1)
    return pose, cov.copy()


def test_anchors_refute_a_loop_locked_onto_a_wrong_drive():
    """The suburb 501 failure: the first fix was 18 deg and 12 m wrong and every later fix
    of the closed loop searched around the loop's wrong prediction, so all agree with a
    rigidly moved drive and the batch keeps it. Anchor fixes from each frame's own coarse
    prior (30 % of them gross outliers) refute it: the result follows the anchors and the
    truth; with the loop right the anchors change nothing."""
    rng, T_gt, odom, fix, cov = _drive(11)
    cfg = FusionConfig()
    dt, use = np.full(N - 1, DT_S), np.ones(N, bool)
    wrong_drive = _rigidly_moved(T_gt, 18.0, (8.0, -9.0))
    loop_fix = wrong_drive + rng.normal(0, [0.3, 0.3, 0.005], (N, 3))
    anchors = _anchors(rng, T_gt, cov)
    # the coarse box prior at the wrong start, as the localizer's batch has it
    args = (cfg, wrong_drive[0], BOX_PRIOR_COV, odom, dt, loop_fix, cov, use)
    locked = solve_batch(*args, initial=wrong_drive)
    assert np.median(position_errors_m(locked.poses, T_gt)) > 5.0 and locked.referee == "off"
    res = solve_batch(*args, initial=wrong_drive, anchors=anchors)
    assert res.referee == "anchors" and not res.fallback
    assert res.n_anchors == 30 and res.anchor_inliers_of_loop < 5 and res.anchor_inliers >= 15
    assert np.median(position_errors_m(res.poses, T_gt)) < 1.0
    # the loop right: kept, the anchors add nothing to the graph
    right = (cfg, T_gt[0], PRIOR_COV, odom, dt, fix, cov, use)
    plain = solve_batch(*right)
    kept = solve_batch(*right, anchors=anchors)
    assert kept.referee == "loop" and kept.anchor_inliers >= 15
    np.testing.assert_allclose(kept.poses, plain.poses)
    # too few anchors: no referee
    few = np.full((N, 3), np.nan)
    few[[0, 100]] = anchors[0][[0, 100]]
    assert solve_batch(*args, initial=wrong_drive, anchors=(few, cov)).referee == "off"


def _scattered_loop(seed: int):
    """A drive whose loop fixes are all scattered 0-30 m, from a prior 20 deg and 8.5 m off:
    (rng, truth, fix covariances, the positional arguments of solve_batch)."""
    rng, T_gt, odom, fix, cov = _drive(seed)
    dt, use = np.full(N - 1, DT_S), np.ones(N, bool)
    scattered = fix.copy()
    scattered[:, :2] += rng.uniform(-30, 30, (N, 2))
    prior = _rigidly_moved(T_gt, 20.0, (6.0, 6.0))[0]
    return rng, T_gt, cov, (FusionConfig(), prior, BOX_PRIOR_COV, odom, dt, scattered, cov, use)


def test_anchors_replace_fixes_that_are_too_few_to_trust():
    """Every loop fix wrong and scattered (the fallback would leave the odometry alone from a
    wrong prior): good anchors give the drive instead."""
    rng, T_gt, cov, args = _scattered_loop(12)
    res = solve_batch(*args, anchors=_anchors(rng, T_gt, cov, outliers=0.1))
    assert res.referee == "anchors" and not res.fallback
    assert np.median(position_errors_m(res.poses, T_gt)) < 1.0


def test_the_fallback_says_whether_fixes_or_anchors_were_too_few(caplog):
    """Scattered loop fixes: the fallback counts the fixes; scattered anchors too: it counts
    the anchors, and its log line says which (it had said "fixes" with the anchors' count)."""
    rng, T_gt, cov, args = _scattered_loop(12)
    with caplog.at_level(logging.WARNING, logger="sibcl_fg.fusion.batch"):
        res = solve_batch(*args)
    assert res.fallback and re.search(r"only \d+ of \d+ fixes agree", caplog.text)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="sibcl_fg.fusion.batch"):
        res = solve_batch(*args, anchors=_anchors(rng, T_gt, cov, outliers=1.0))
    assert res.referee == "anchors" and res.fallback and res.anchor_inliers == 0
    assert f"only 0 of {res.n_anchors} anchors agree" in caplog.text


def test_refit_on_inliers_removes_the_pull_of_consistent_outliers():
    """Rural 203: the first 60 of 120 fixes agree on a place 10 m along the road (the loop
    locked there) and the robust kernel, though it down-weights each, lets all of them pull
    the drive back through the odometry. Solving again from the agreeing fixes alone
    (fallback.refit_inliers) removes that pull."""
    n = 120
    rng = np.random.default_rng(21)
    T_gt = curvy_path(n, DT_S, speed_mps=8.0, seed=21)
    odom = drift_odometry(T_gt, OdomDriftModel(scale_error=0.005), rng)
    fix, cov, _ = draw_fixes(T_gt, FixErrorModel(0.3, 0.3, 1.0), rng)
    fix[:60, :2] += np.array([8.0, -6.0])
    dt, use = np.full(n - 1, DT_S), np.ones(n, bool)
    # covariances as wide as the calibrated ones (sigma ~1.2 m): 10 m is only ~8 sigma
    args = (T_gt[0], PRIOR_COV, odom, dt, fix, 16.0 * cov, use)
    # Cauchy's cost grows without bound, so each outlier keeps pulling: the refit's premise
    cauchy = {"robust": "cauchy", "batch_robust": "cauchy"}
    off = from_dict(FusionConfig, {"fallback": {"refit_inliers": False}, "fix": cauchy})
    pulled = solve_batch(off, *args)
    refit = solve_batch(from_dict(FusionConfig, {"fix": cauchy}), *args)
    e_pulled = np.median(position_errors_m(pulled.poses, T_gt)[60:])
    e_refit = np.median(position_errors_m(refit.poses, T_gt)[60:])
    assert e_refit < 0.2 * e_pulled and e_refit < 0.15, (e_refit, e_pulled)
    assert not refit.inlier[:60].any() and refit.inlier[60:].mean() > 0.9
    # Geman-McClure bounds each fix's cost: the same 60 fixes do not pull even without the refit
    gm = from_dict(FusionConfig, {"fallback": {"refit_inliers": False}, "fix": {"robust": "gm"}})
    e_gm = np.median(position_errors_m(solve_batch(gm, *args).poses, T_gt)[60:])
    assert e_gm < 0.15 and e_gm < 0.2 * e_pulled, (e_gm, e_pulled)
    # fix.batch_robust sets the batch's kernel alone (the online pass keeps fix.robust)
    bgm = from_dict(
        FusionConfig, {"fallback": {"refit_inliers": False}, "fix": {"batch_robust": "gm"}}
    )
    e_bgm = np.median(position_errors_m(solve_batch(bgm, *args).poses, T_gt)[60:])
    assert e_bgm == pytest.approx(e_gm)
    with pytest.raises(ConfigError, match=r"batch_robust: expected one of"):
        from_dict(FusionConfig, {"fix": {"batch_robust": "fancy"}})
    # a config changed after its checks is refused too, not solved without a kernel
    bgm.fix.batch_robust = "fancy"
    with pytest.raises(ValueError, match=r"fix.batch_robust must be one of"):
        solve_batch(bgm, *args)


def test_map_bias_absorbs_two_regions():
    """Two shifted regions (frames 150-300 by 2 m east, 420-560 by 1.5 m north) on an
    800-frame drive: both are found, and the map between them is held at zero as firmly as
    before the first and after the second."""
    from sibcl_fg.fusion.map_bias import offset_regions

    rng = np.random.default_rng(5)
    n = 800
    T_gt = curvy_path(n, DT_S, speed_mps=6.0, seed=5)
    odom = drift_odometry(T_gt, OdomDriftModel(scale_error=0.01, yaw_bias_deg_per_m=0.01), rng)
    fix, cov, _ = draw_fixes(T_gt, FixErrorModel(0.3, 0.3, 1.0), rng)
    fix[150:300, :2] += [2.0, 0.0]
    fix[420:560, :2] += [0.0, 1.5]
    args = (T_gt[0], PRIOR_COV, odom, np.full(n - 1, DT_S), fix, cov, np.ones(n, bool))
    res = solve_batch(FusionConfig(), *args)
    err = position_errors_m(res.poses, T_gt)
    regions = offset_regions(res.map_offset)
    assert len(regions) == 2
    for (a, b, off), (a0, b0, off0) in zip(
        regions, [(150, 299, (2.0, 0.0)), (420, 559, (0.0, 1.5))], strict=True
    ):
        assert abs(a - a0) <= 5 and abs(b - b0) <= 5 and np.hypot(*(off - off0)) < 0.6
    assert np.median(err) < 0.3 and np.median(err[310:410]) < 0.3

"""Anchor fixes online (sibcl_fg.fusion.anchors): a loop locked onto a rigidly moved drive is
refuted by anchors that agree with each other, not by one confident wrong anchor, by
scattered ones, or by a few agreeing on one wrong place where as many agree with the loop."""

from __future__ import annotations

import math

import numpy as np

from sibcl_fg.fusion.anchors import (
    mahalanobis2,
    refuting_anchors,
    restart_pose,
    world_correction,
)
from sibcl_fg.fusion.se2 import compose
from sibcl_fg.fusion.simulate import curvy_path


def _moved(T: np.ndarray, M: np.ndarray) -> np.ndarray:
    return compose(np.broadcast_to(M, T.shape), T)


def test_a_rigidly_moved_loop_is_refuted_by_consistent_anchors():
    T_gt = curvy_path(300, 0.1, speed_mps=8.0, seed=3)
    idx = np.array([100, 110, 120])
    M = np.array([6.0, -4.0, math.radians(15.0)])  # the loop's error: one rigid world motion
    ests = _moved(T_gt[idx], M)
    rng = np.random.default_rng(0)
    anchors = T_gt[idx] + rng.normal(0, [0.4, 0.4, 0.005], (3, 3))
    yes = np.ones(3, bool)
    assert (
        refuting_anchors(ests, anchors, yes, agree_m=3.0, agree_deg=5.0, min_support=3) is not None
    )
    # the correction is the inverse of the loop's error (up to the anchors' noise)
    C = world_correction(anchors[-1], ests[-1])
    np.testing.assert_allclose(_moved(ests, C)[:, :2], anchors[:, :2], atol=1.5)
    # one anchor agreeing with the loop: two support the correction, too few
    assert refuting_anchors(ests, anchors, np.array([True, False, True]), 3.0, 5.0, 3) is None
    # the oldest anchor a gross outlier: no common correction
    bad = anchors.copy()
    bad[0, :2] += [15.0, 0.0]
    assert refuting_anchors(ests, bad, yes, 3.0, 5.0, 3) is None
    # scattered anchors (each wrong its own way) refute nothing
    scattered = anchors + np.array([[8.0, 0, 0], [0, -8.0, 0], [-8.0, 0, 0]])
    assert refuting_anchors(ests, scattered, yes, 3.0, 5.0, 3) is None
    assert refuting_anchors(ests[:0], anchors[:0], yes[:0], 3.0, 5.0, 3) is None


def test_a_repeated_block_does_not_outvote_a_window_that_agrees_with_the_loop():
    """The suburb 501 false restart: the loop is right, three anchors in a row agree on a
    place 10 m along the street (a repeated block); the three before them agree with the
    loop. Refuted only when the wrong three are not matched by as many agreeing ones."""
    T_gt = curvy_path(300, 0.1, speed_mps=8.0, seed=4)
    idx = np.arange(150, 210, 10)
    ests = T_gt[idx].copy()  # the loop is right
    anchors = T_gt[idx].copy()
    anchors[3:] = _moved(anchors[3:], np.array([10.0, 2.0, 0.0]))  # one wrong place
    disagree = np.array([False, False, False, True, True, True])
    assert refuting_anchors(ests, anchors, disagree, 3.0, 5.0, 3) is None
    # only one agreeing with the loop in the window: the three wrong ones carry it
    assert refuting_anchors(ests[2:], anchors[2:], disagree[2:], 3.0, 5.0, 3) is not None


def test_the_restart_pools_the_refuting_anchors():
    """The 202 warm-up restart: five anchors refute a loop 14 m off; the newest is 2.5 m off
    the truth, the four before it 0.2 m. The loop restarts at the pooled anchors (carried to
    the newest frame by the loop's own motion), near the truth, not at the newest one, and
    the restart covariance covers what the anchors disagree by."""
    T_gt = curvy_path(100, 0.1, speed_mps=8.0, seed=6)
    idx = np.arange(4, 9)
    ests = _moved(T_gt[idx], np.array([-3.0, -13.0, math.radians(-3.0)]))
    rng = np.random.default_rng(1)
    anchors = T_gt[idx] + rng.normal(0, [0.2, 0.2, 0.003], (5, 3))
    anchors[-1, :2] += [1.5, -2.0]  # an imprecise newest anchor, 2.5 m off
    support = refuting_anchors(ests, anchors, np.ones(5, bool), 3.0, 5.0, 3)
    assert support is not None and support.sum() >= 3
    C_newest = np.diag([0.09, 0.09, 1e-4])
    pose, cov = restart_pose(ests, anchors, support, C_newest)
    assert np.hypot(*(pose - T_gt[idx[-1]])[:2]) < 0.5
    assert np.hypot(*(anchors[-1] - T_gt[idx[-1]])[:2]) > 2.0
    assert np.all(np.linalg.eigvalsh(cov - C_newest) >= -1e-12)  # never surer than the anchor
    assert cov[0, 0] + cov[1, 1] > 1.0  # the newest anchor's 2.5 m disagreement shows
    # anchors that agree exactly: the pooled pose is theirs (carried), the covariance the anchor's
    exact = T_gt[idx].copy()
    pose, cov = restart_pose(ests, exact, np.ones(5, bool), C_newest)
    np.testing.assert_allclose(pose, T_gt[idx[-1]], atol=1e-9)
    np.testing.assert_allclose(cov, C_newest, atol=1e-12)
    # a floor on the position sigmas (the anchors' agreement radius): yaw untouched
    pose3, cov3 = restart_pose(ests, exact, np.ones(5, bool), C_newest, min_sigma_m=3.0)
    np.testing.assert_allclose(pose3, pose)
    np.testing.assert_allclose(np.linalg.eigvalsh(cov3[:2, :2]), [9.0, 9.0])
    assert cov3[2, 2] == C_newest[2, 2]
    # no refutation: None
    assert refuting_anchors(ests, exact, np.zeros(5, bool), 3.0, 5.0, 3) is None


def test_mahalanobis2_of_an_anchor():
    C = np.diag([4.0, 1.0, math.radians(2.0) ** 2])
    assert mahalanobis2(np.array([2.0, 0.0, 0.0]), np.zeros(3), C) == 1.0
    # yaw wraps: 359 deg is 1 deg away from 0
    d2 = mahalanobis2(np.array([0.0, 0.0, math.radians(359.0)]), np.zeros(3), C)
    assert abs(d2 - 0.25) < 1e-9
    assert mahalanobis2(np.full(3, np.nan), np.zeros(3), C) == math.inf
    assert mahalanobis2(np.ones(3), np.zeros(3), np.zeros((3, 3))) == math.inf

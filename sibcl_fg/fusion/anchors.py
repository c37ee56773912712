"""Anchor fixes online: when do fixes from each frame's own coarse prior, blind to the loop,
refute the loop's estimate?

A closed loop searches every fix around its own prediction, so once it has locked onto a
wrong pose its fixes agree with it. An anchor (a fix of the frame from the paper's prior box,
as a GPS gives it) does not depend on the loop. Over a window of the latest anchors, the loop
is refuted when at least ``n`` of them disagree with the estimate (Mahalanobis^2 above the
gate) and agree with each other, one rigid correction of the world (the newest anchor times
the inverse of its estimate) moving each of their estimates onto its anchor within
``agree_m`` and ``agree_deg``, while fewer than half as many anchors of the window agree with
the estimate. A single confident wrong anchor, scattered ones, or a few that agree on the
same wrong place where as many agree with the loop, refute nothing. The loop restarts at the
refuting anchors pooled (:func:`restart_pose`). No gtsam here.
"""

from __future__ import annotations

import math

import numpy as np

from .noise import floor_position_cov, nees
from .se2 import between, compose, inverse, wrap_rad


def mahalanobis2(pose: np.ndarray, est: np.ndarray, cov_world: np.ndarray) -> float:
    """Squared Mahalanobis distance of ``pose`` (3,) to ``est`` (3,) under ``cov_world`` (3, 3)
    (:func:`~sibcl_fg.fusion.noise.nees`; inf when it is not finite or singular)."""
    d2 = float(nees(np.asarray(pose, float) - np.asarray(est, float), np.asarray(cov_world)))
    return d2 if math.isfinite(d2) else math.inf


def fix_cost(poses: np.ndarray, fixes: np.ndarray, covs: np.ndarray, k: float) -> float:
    """How badly a trajectory explains fixes: the Cauchy cost ``sum log(1 + m2 / k^2)`` of
    each fix (N, 3) against the trajectory's pose (N, 3) of its frame, m2 its Mahalanobis^2
    under the fix's world covariance (N, 3, 3); rows without a finite distance count nothing.
    Robust, so that one gross fix cannot decide between two trajectories."""
    m2 = nees(np.asarray(fixes, float) - np.asarray(poses, float), np.asarray(covs, float))
    m2 = m2[np.isfinite(m2)]
    return float(np.log1p(m2 / (k * k)).sum())


def world_correction(anchor: np.ndarray, est: np.ndarray) -> np.ndarray:
    """The world motion (3,) that moves the estimate ``est`` onto ``anchor``: anchor * est^-1."""
    return compose(np.asarray(anchor, float), inverse(np.asarray(est, float)))


def refuting_anchors(
    ests: np.ndarray,
    anchors: np.ndarray,
    disagree: np.ndarray,
    agree_m: float,
    agree_deg: float,
    min_support: int,
) -> np.ndarray | None:
    """The anchors that refute the estimates, as a mask (M,), or None when they do not.

    The anchors (M, 3) of a window are each judged against their frame's estimate ``ests``
    (M, 3) (``disagree`` (M,) bool: outside the gate). They refute the estimates when the
    newest disagrees, at least ``min_support`` of the disagreeing ones (the newest included)
    are moved onto their anchors, within ``agree_m`` metres and ``agree_deg`` degrees, by the
    newest anchor's world correction, and fewer than half as many agree with the estimates.
    Anchors that agree with each other on a wrong place (a repeated block along a street)
    do not outvote a window in which as many agree with the loop. The mask marks the
    disagreeing anchors so moved (the support)."""
    ests, anchors = np.asarray(ests, float), np.asarray(anchors, float)
    disagree = np.asarray(disagree, bool)
    if len(ests) == 0 or not disagree[-1]:
        return None
    C = world_correction(anchors[-1], ests[-1])
    moved = compose(np.broadcast_to(C, ests.shape), ests)
    d_m = np.hypot(*(moved[:, :2] - anchors[:, :2]).T)
    d_deg = np.degrees(np.abs(wrap_rad(moved[:, 2] - anchors[:, 2])))
    support = disagree & (d_m <= agree_m) & (d_deg <= agree_deg)
    n_support, against = int(support.sum()), int((~disagree).sum())
    return support if n_support >= min_support and 2 * against < n_support else None


def restart_pose(
    ests: np.ndarray,
    anchors: np.ndarray,
    support: np.ndarray,
    cov_newest: np.ndarray,
    min_sigma_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Where to restart a refuted loop: the anchors of the ``support`` (mask (M,)), each carried
    to the newest frame by the motion between their estimates (the loop's odometry), pooled.
    Position: the median of the carried anchors, yaw: their circular mean; covariance: the
    newest anchor's (3, 3) plus the spread of the carried anchors about the pooled pose, so
    the restart is as sure as the anchors agree (one imprecise newest anchor no longer
    decides where the loop restarts), its position sigmas at least ``min_sigma_m`` (m; the
    anchors only had to agree that well: anchors of nearby frames see the same scene and
    may share one error, so their agreement is no proof of precision)."""
    ests, anchors = np.asarray(ests, float), np.asarray(anchors, float)
    idx = np.flatnonzero(np.asarray(support, bool))
    rel = between(ests[idx], np.broadcast_to(ests[-1], (len(idx), 3)))
    carried = compose(anchors[idx], rel)
    pose = np.empty(3)
    pose[:2] = np.median(carried[:, :2], 0)
    pose[2] = math.atan2(np.sin(carried[:, 2]).mean(), np.cos(carried[:, 2]).mean())
    d = carried - pose
    d[:, 2] = wrap_rad(d[:, 2])
    spread = d.T @ d / max(len(idx) - 1, 1)
    return pose, floor_position_cov(np.asarray(cov_newest, float) + spread, min_sigma_m)


__all__ = [
    "fix_cost",
    "mahalanobis2",
    "refuting_anchors",
    "restart_pose",
    "world_correction",
]

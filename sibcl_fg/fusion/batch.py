"""Offline fusion: Levenberg-Marquardt over a whole drive, with alternative fixes and a
never-worse fallback to odometry.

The graph is the online one (:mod:`sibcl_fg.fusion.online`): a Gaussian prior on X(0), one
``gtsam.BetweenFactorPose2`` per odometry step (missing ones bridged at constant velocity) and
one robust ``gtsam.PriorFactorPose2`` per fix. A frame may offer alternative fixes (the search's
other strong modes): the smoother then solves a max-mixture by alternation: solve, give each
frame the candidate nearest the estimate (Mahalanobis), solve again, until no frame changes
(at most ``hypotheses.max_rounds``). The solve runs from two starts, the given one (e.g. the
online estimate) and dead reckoning moved rigidly onto the fixes (:func:`fix_aligned_start`),
and keeps the one with the lower graph error: an online run that locked onto a few wrong
fixes and gated the good ones does not pin the batch to its mistake. At the end the fixes are
checked against the result: when too few agree with it (``fallback``), every fix is dropped
and the drive is the prior plus odometry, flagged in :class:`BatchResult` so that a summary
can say so; otherwise (``fallback.refit_inliers``) it is solved once more from the fixes that
agree with it alone, so that many consistent outliers, each pulling a little through the
robust kernel, do not add up along the odometry.

Every fix of a closed loop searches around the loop's own prediction, so a loop that locked
onto a wrong pose gets fixes that agree with it: they cannot outvote it. Anchor fixes, each
from its frame's coarse prior and blind to the loop, are the referee (:func:`_referee`): the
drive is also solved from the anchors and the odometry alone, and when the loop's result
agrees with too few of the anchors that this one agrees with, the result is the anchors'
with the loop fixes that agree with it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Literal

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from . import map_bias
from .config import FusionConfig
from .graph import (
    as_array,
    bool_array,
    bridge_deltas,
    check_drive,
    check_robust,
    fix_noise,
    gaussian,
    pose2,
)
from .noise import (
    body_to_world_cov,
    cv_step_covariance,
    fix_covariance,
    nees,
    odom_step_covariance,
    position_sigma_m,
    step_to_factor_cov,
    world_to_body_cov,
)
from .se2 import dead_reckon, wrap_rad

log = logging.getLogger(__name__)


@dataclass
class BatchResult:
    """The smoothed drive and what the smoother did with the fixes."""

    poses: np.ndarray  # (N, 3) east_m, north_m, yaw_rad
    covs: np.ndarray  # (N, 3, 3) world covariances (NaN when not computed)
    used: np.ndarray  # (N,) bool: a fix of the frame is in the final graph
    hypothesis: np.ndarray  # (N,) int: the candidate used (0 first fix, k alternative, -1 none)
    inlier: np.ndarray  # (N,) bool: the chosen fix agrees with the result (fallback.inlier_chi2)
    fallback: bool  # too few fixes agreed: all were dropped, the result is prior + odometry
    rounds: int  # re-assignment rounds of the alternatives that changed a choice
    map_offset: np.ndarray | None = None  # (N, 2) east, north m: the map's offset (map_bias)
    referee: str = "off"  # off (too few anchors) | loop (kept) | anchors (the loop refuted)
    n_anchors: int = 0  # usable anchor fixes
    anchor_inliers: int = 0  # anchors agreeing with the result
    anchor_inliers_of_loop: int = 0  # anchors agreeing with the loop fixes' result
    n_given: int = 0  # usable fixes given to the batch (the refit keeps the agreeing ones)

    @property
    def n_fixes(self) -> int:
        return int(self.used.sum())


@dataclass
class _Drive:
    """The checked inputs of one batch problem."""

    prior: gtsam.PriorFactorPose2
    odometry: list[gtsam.BetweenFactorPose2]
    cand_pose: np.ndarray  # (N, K, 3) candidates, the first fix first
    cand_cov: np.ndarray  # (N, K, 3, 3) their floored world covariances
    valid: np.ndarray  # (N, K) usable candidates
    start: np.ndarray  # (N, 3) the first linearisation point
    dead: np.ndarray  # (N, 3) dead reckoning from the prior
    step_m: np.ndarray  # (N-1,) distance travelled in each odometry step
    jumps: np.ndarray  # frames where the map offset may jump (map_bias)
    offset0: np.ndarray | None  # (N, 2) the map offsets the jumps give (None: no map offsets)
    anchor_pose: np.ndarray  # (N, 3) anchor fixes (NaN: none)
    anchor_cov: np.ndarray  # (N, 3, 3) their floored world covariances
    anchor_valid: np.ndarray  # (N,) usable anchors


def _odometry_factors(
    cfg: FusionConfig, deltas: np.ndarray, dt_s: np.ndarray, first_step: int = 0
) -> tuple:
    """The between factors of the drive (missing steps bridged) and the bridged mask;
    ``first_step``: the index in the drive of the first step (the odometry's startup)."""
    filled, bridged = bridge_deltas(deltas, dt_s)
    index = first_step + np.arange(len(filled))
    C_step = np.where(
        bridged[:, None, None],
        cv_step_covariance(cfg.odom),
        odom_step_covariance(filled, cfg.odom, index),
    )
    C_factor = step_to_factor_cov(filled, C_step)
    factors = [
        gtsam.BetweenFactorPose2(X(k), X(k + 1), pose2(filled[k]), gaussian(C_factor[k]))
        for k in range(len(filled))
    ]
    return factors, filled, bridged


def _candidates(
    cfg: FusionConfig,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
    use_fix: np.ndarray,
    alternatives: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidates (N, K, 3), floored covariances (N, K, 3, 3) and the usable mask (N, K)."""
    n = len(fix_pose)
    poses, covs = fix_pose[:, None], fix_cov_world[:, None]
    if alternatives is not None:
        alt_pose = as_array("alternative poses", alternatives[0], (n, None, 3))
        alt_cov = as_array("alternative covariances", alternatives[1], (n, alt_pose.shape[1], 3, 3))
        poses = np.concatenate([poses, alt_pose], 1)
        covs = np.concatenate([covs, alt_cov], 1)
    C = fix_covariance(covs, cfg.fix)
    valid = np.isfinite(poses).all(-1) & np.isfinite(C).all((-1, -2))
    valid &= np.nan_to_num(position_sigma_m(C), nan=np.inf) <= cfg.fix.max_sigma_m
    valid &= use_fix[:, None]
    return poses, np.where(valid[..., None, None], C, np.eye(3)), valid


def _graph(
    cfg: FusionConfig,
    drive: _Drive,
    choice: np.ndarray,
    anchors: np.ndarray | None = None,
    kernel: str | None = None,
) -> gtsam.NonlinearFactorGraph:
    """Prior, odometry, the chosen fix of every frame (``choice`` -1: none) and the anchor
    fixes of the frames in ``anchors`` (N,) bool, each in the M-estimator ``kernel`` (default:
    the batch's, ``fix.batch_robust`` or ``fix.robust``)."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(drive.prior)
    for factor in drive.odometry:
        graph.add(factor)
    biased = drive.offset0 is not None
    if biased:
        for factor in map_bias.bias_factors(cfg.map_bias, drive.step_m, drive.jumps,
                                            drive.offset0):  # fmt: skip
            graph.add(factor)
    inflate = cfg.fix.inflation  # the loop's fixes only (their errors are correlated)
    fixes = [(k, drive.cand_pose[k, choice[k]], drive.cand_cov[k, choice[k]], inflate)
             for k in np.flatnonzero(choice >= 0)]  # fmt: skip
    if anchors is not None:
        fixes += [(k, drive.anchor_pose[k], drive.anchor_cov[k], 1.0)
                  for k in np.flatnonzero(anchors)]  # fmt: skip
    for k, T, C, f in fixes:
        noise = fix_noise(world_to_body_cov(C, T[2]), cfg.fix, kernel or _kernel(cfg), f)
        if biased:
            graph.add(map_bias.fix_factor(int(k), pose2(T), noise))
        else:
            graph.add(gtsam.PriorFactorPose2(X(int(k)), pose2(T), noise))
    return graph


def _kernel(cfg: FusionConfig) -> str:
    """The batch's M-estimator of the fixes."""
    return cfg.fix.batch_robust or cfg.fix.robust


@dataclass
class _Solution:
    poses: np.ndarray  # (N, 3)
    offset: np.ndarray | None  # (N, 2) map offsets, with map_bias
    values: gtsam.Values

    def in_map(self) -> np.ndarray:
        """The poses as the map sees them (where the fixes measure them)."""
        if self.offset is None:
            return self.poses
        return np.concatenate([self.poses[:, :2] + self.offset, self.poses[:, 2:]], 1)


def _lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Values:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()


def _optimise(
    cfg: FusionConfig,
    drive: _Drive,
    graph: gtsam.NonlinearFactorGraph,
    start: np.ndarray,
    offset: np.ndarray | None = None,
) -> _Solution:
    """LM from ``start`` (N, 3) (and, with map bias, from the map offsets ``offset`` or those
    of the jumps)."""
    n = len(start)
    values = gtsam.Values()
    for k, T in enumerate(start):
        values.insert(X(k), pose2(T))
    if drive.offset0 is not None:
        map_bias.insert_offsets(values, drive.offset0 if offset is None else offset)
    result = _lm(graph, values)
    poses = np.array([[result.atPose2(X(k)).x(), result.atPose2(X(k)).y(),
                       result.atPose2(X(k)).theta()] for k in range(n)])  # fmt: skip
    offs = map_bias.read_offsets(result, n) if drive.offset0 is not None else None
    return _Solution(poses, offs, result)


def _mahalanobis2(drive: _Drive, poses: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance (N, K) of every candidate to the estimate (inf: unusable)."""
    m2 = nees(drive.cand_pose - poses[:, None], drive.cand_cov)  # NaN where unusable
    return np.where(drive.valid & np.isfinite(m2), m2, np.inf)


def _nearest(drive: _Drive, poses: np.ndarray) -> np.ndarray:
    """Each frame's candidate nearest the estimate (-1 where none is usable)."""
    m2 = _mahalanobis2(drive, poses)
    return np.where(drive.valid.any(1), np.argmin(m2, 1), -1)


def _agreeing(
    cfg: FusionConfig, drive: _Drive, choice: np.ndarray, poses: np.ndarray
) -> np.ndarray:
    """The frames whose chosen fix agrees with the estimate (N,) bool."""
    m2 = _mahalanobis2(drive, poses)
    chosen = np.take_along_axis(m2, np.maximum(choice, 0)[:, None], 1)[:, 0]
    return (choice >= 0) & (chosen <= cfg.fallback.inlier_chi2)


def _anchors_agreeing(cfg: FusionConfig, drive: _Drive, poses: np.ndarray) -> np.ndarray:
    """The usable anchors that agree with the estimate (N,) bool (``fallback.inlier_chi2``)."""
    m2 = nees(drive.anchor_pose - poses, drive.anchor_cov)  # NaN where unusable
    return drive.anchor_valid & (m2 <= cfg.fallback.inlier_chi2)


def _too_few_agree(cfg: FusionConfig, n_used: int, n_inliers: int) -> bool:
    fb = cfg.fallback
    if not fb.enabled or n_used == 0:
        return False
    return n_inliers < fb.min_inliers or n_inliers < fb.min_inlier_fraction * n_used


def _prepare(
    cfg: FusionConfig,
    prior_pose: np.ndarray,
    prior_cov_world: np.ndarray,
    deltas: np.ndarray,
    dt_s: np.ndarray,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
    use_fix: np.ndarray,
    initial: np.ndarray | None,
    alternatives: tuple[np.ndarray, np.ndarray] | None,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    first_step: int = 0,
) -> _Drive:
    check_robust(cfg.fix)
    T_prior, C_prior, deltas, dt_s, fix_pose, fix_cov_world = check_drive(
        prior_pose, prior_cov_world, deltas, dt_s, fix_pose, fix_cov_world
    )
    n = len(fix_pose)
    use_fix = bool_array("use_fix", use_fix, n)
    odometry, filled, bridged = _odometry_factors(cfg, deltas, dt_s, first_step)
    prior = gtsam.PriorFactorPose2(
        X(0), pose2(T_prior), gaussian(world_to_body_cov(C_prior, T_prior[2]))
    )
    cand_pose, cand_cov, valid = _candidates(cfg, fix_pose, fix_cov_world, use_fix, alternatives)
    dead = dead_reckon(T_prior, filled)
    start = dead if initial is None else as_array("initial", initial, (n, 3))
    log.debug("batch: %d frames, %d bridged steps", n, int(bridged.sum()))
    step_m = np.hypot(filled[:, 0], filled[:, 1])
    jumps, offset0 = np.zeros(0, dtype=int), None
    if cfg.map_bias.enabled:
        first = np.argmax(valid, 1)
        fix_first = cand_pose[np.arange(n), first]
        # the jumps are in fix minus dead reckoning (moved onto the fixes), never minus the
        # start: an online pass that followed the shifted fixes hides every jump
        ref = fix_aligned_start(dead, fix_first, valid.any(1))
        ref = dead if ref is None else ref
        travelled_m = np.concatenate([[0.0], np.cumsum(step_m)])
        jumps, steps = map_bias.find_jumps(cfg.map_bias, fix_first[:, :2], ref[:, :2],
                                           valid.any(1), travelled_m)  # fmt: skip
        # no jump, no offsets: the graph without them (a walk held at zero changes nothing
        # but the batch's warm start)
        offset0 = map_bias.jump_offsets(n, jumps, steps) if len(jumps) else None
        log.info("batch: map offset may jump at frames %s", jumps.tolist())
    if anchors is None:
        a_pose, a_cov, a_valid = np.full((n, 3), np.nan), np.broadcast_to(np.eye(3), (n, 3, 3)), \
            np.zeros(n, bool)  # fmt: skip
    else:
        a_pose = as_array("anchor poses", anchors[0], (n, 3))
        a_cov = as_array("anchor covariances", anchors[1], (n, 3, 3))
        a_pose, a_cov, a_valid = _candidates(cfg, a_pose, a_cov, np.ones(n, bool), None)
        a_pose, a_cov, a_valid = a_pose[:, 0], a_cov[:, 0], a_valid[:, 0]
    return _Drive(prior, odometry, cand_pose, cand_cov, valid, start, dead, step_m, jumps, offset0,
                  a_pose, np.array(a_cov), a_valid)  # fmt: skip


FIX_ALIGN_RADIUS_M = 3.0
"""m: a fix within this distance of the moved dead reckoning counts for its alignment."""
FIX_ALIGN_HYPOTHESES = 200
"""At most this many fixes (evenly spread) are tried as the anchor of the alignment."""
SECOND_START_BELOW_AGREEING = 0.9
"""The batch tries the start aligned to the fixes when fewer than this share of the chosen
fixes agree with the result from the given start (``fallback.inlier_chi2``)."""


def fix_aligned_start(
    dead: np.ndarray, fix_pose: np.ndarray, valid: np.ndarray
) -> np.ndarray | None:
    """Dead reckoning ``dead`` (N, 3) moved by the SE(2) motion that puts it onto one fix
    (pose and yaw) and brings the most fixes ``fix_pose`` (N, 3, usable where ``valid``)
    within :data:`FIX_ALIGN_RADIUS_M` (ties: the smaller sum of those distances); None with
    fewer than 3 usable fixes. Odometry drift makes this a local agreement only, which is all
    a starting point needs."""
    idx = np.flatnonzero(valid)
    if len(idx) < 3:
        return None
    anchors = idx[np.unique(np.linspace(0, len(idx) - 1, min(len(idx), FIX_ALIGN_HYPOTHESES))
                            .astype(int))]  # fmt: skip
    dyaw = wrap_rad(fix_pose[anchors, 2] - dead[anchors, 2])  # (H,)
    c, s = np.cos(dyaw), np.sin(dyaw)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (H, 2, 2)
    t = fix_pose[anchors, :2] - np.einsum("hij,hj->hi", R, dead[anchors, :2])
    moved = np.einsum("hij,mj->hmi", R, dead[idx, :2]) + t[:, None]  # (H, M, 2)
    d = np.linalg.norm(moved - fix_pose[idx, :2], axis=-1)
    near = d < FIX_ALIGN_RADIUS_M
    score = near.sum(1) - np.where(near, d, 0.0).sum(1) / (FIX_ALIGN_RADIUS_M * (len(idx) + 1))
    h = int(np.argmax(score))
    out = dead.copy()
    out[:, :2] = dead[:, :2] @ R[h].T + t[h]
    out[:, 2] = wrap_rad(dead[:, 2] + dyaw[h])
    return out


def _solve_from(
    cfg: FusionConfig, drive: _Drive, start: np.ndarray
) -> tuple[_Solution, np.ndarray, int, gtsam.NonlinearFactorGraph]:
    """LM from ``start`` with the alternation over the candidates: (solution, choice, rounds
    that changed it, the final graph)."""
    # the first usable candidate (the fix itself unless it is unusable)
    choice = np.where(drive.valid.any(1), np.argmax(drive.valid, 1), -1)
    graph = _graph(cfg, drive, choice)
    if drive.offset0 is not None and _kernel(cfg) == "gm":
        # a bounded kernel gives the fixes of a shifted region no pull on its offset once they
        # are a few sigmas off: reach the offsets under Cauchy first, then bound the costs
        # (one step of graduated non-convexity; from the plain start gm stopped with the
        # offset half found and 0.4 m of error outside the region, tests/fusion)
        warm = _optimise(cfg, drive, _graph(cfg, drive, choice, kernel="cauchy"), start)
        sol = _optimise(cfg, drive, graph, warm.poses, warm.offset)
    else:
        sol = _optimise(cfg, drive, graph, start)
    rounds = 0
    while drive.cand_pose.shape[1] > 1 and rounds < cfg.hypotheses.max_rounds:
        new = _nearest(drive, sol.in_map())
        if np.array_equal(new, choice):
            break
        choice, rounds = new, rounds + 1
        graph = _graph(cfg, drive, choice)
        sol = _optimise(cfg, drive, graph, sol.poses, sol.offset)
    return sol, choice, rounds, graph


REFEREE_MIN_ANCHORS = 3
"""The anchors referee the loop's fixes from this many usable anchors on."""


@dataclass
class _Referee:
    verdict: str  # off | loop | anchors
    n_anchors: int
    inliers_of_loop: int  # anchors agreeing with the loop fixes' result
    solution: _Solution | None  # the anchors' own solution (None: not computed)
    inliers: int  # anchors agreeing with it


def _referee(cfg: FusionConfig, drive: _Drive, sol: _Solution) -> _Referee:
    """Judge the loop fixes' result ``sol`` by the anchors: solve prior + odometry + anchors
    (from ``sol`` and from dead reckoning moved onto the anchors, the lower error kept) and
    refute ``sol`` when it agrees with fewer than ``fallback.referee_keep_share`` of the
    anchors this solution agrees with."""
    n_anchors = int(drive.anchor_valid.sum())
    of_loop = int(_anchors_agreeing(cfg, drive, sol.in_map()).sum())
    if n_anchors < REFEREE_MIN_ANCHORS:
        return _Referee("off", n_anchors, of_loop, None, 0)
    none = np.full(len(drive.start), -1)
    graph = _graph(cfg, drive, none, anchors=drive.anchor_valid)
    best = _optimise(cfg, drive, graph, sol.poses, sol.offset)
    aligned = fix_aligned_start(drive.dead, drive.anchor_pose, drive.anchor_valid)
    if aligned is not None:
        other = _optimise(cfg, drive, graph, aligned)
        if graph.error(other.values) < graph.error(best.values):
            best = other
    inliers = int(_anchors_agreeing(cfg, drive, best.in_map()).sum())
    keep = of_loop >= cfg.fallback.referee_keep_share * inliers
    log.info("batch: the loop's result agrees with %d of %d anchors, the anchors' own with %d",
             of_loop, n_anchors, inliers)  # fmt: skip
    return _Referee("loop" if keep else "anchors", n_anchors, of_loop, best, inliers)


REFIT_ROUNDS = 3
"""At most this many solves from the agreeing fixes alone (until the set stops changing)."""


def _refit(
    cfg: FusionConfig, drive: _Drive, sol: _Solution, choice: np.ndarray, anchors: bool
) -> tuple[_Solution, np.ndarray, np.ndarray, gtsam.NonlinearFactorGraph]:
    """Solve again from the chosen fixes (and, with ``anchors``, the anchors) that agree with
    ``sol``, until that set stops changing: (solution, choice with the others dropped, the
    inliers of the original choice, the final graph)."""
    keep = _agreeing(cfg, drive, choice, sol.in_map())
    keep_a = _anchors_agreeing(cfg, drive, sol.in_map()) if anchors else None
    graph = None
    for _ in range(REFIT_ROUNDS):
        graph = _graph(cfg, drive, np.where(keep, choice, -1), anchors=keep_a)
        sol = _optimise(cfg, drive, graph, sol.poses, sol.offset)
        new = _agreeing(cfg, drive, choice, sol.in_map())
        new_a = _anchors_agreeing(cfg, drive, sol.in_map()) if anchors else None
        same_a = keep_a is None or np.array_equal(new_a, keep_a)
        if np.array_equal(new, keep) and same_a:
            break
        keep, keep_a = new, new_a
    assert graph is not None
    return sol, np.where(keep, choice, -1), keep, graph


def solve_batch(
    cfg: FusionConfig,
    prior_pose: np.ndarray,
    prior_cov_world: np.ndarray,
    deltas: np.ndarray,
    dt_s: np.ndarray,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
    use_fix: np.ndarray,
    initial: np.ndarray | None = None,
    compute_covariance: bool | Literal["last"] = True,
    alternatives: tuple[np.ndarray, np.ndarray] | None = None,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    first_step: int = 0,
) -> BatchResult:
    """Offline smoothing of a whole drive of N frames with Levenberg-Marquardt.

    ``deltas`` (N-1, 3) are odometry steps (NaN rows = missing, bridged like online),
    ``dt_s`` (N-1,) their durations, ``fix_pose`` (N, 3) fixes (NaN rows = none),
    ``fix_cov_world`` (N, 3, 3) their solver covariances, ``use_fix`` (N,) which frames' fixes
    to add (e.g. the online decisions); fixes whose floored covariance is not finite or exceeds
    ``max_sigma_m`` are left out as online. ``alternatives``: other candidates of each frame,
    poses (N, K, 3) and covariances (N, K, 3, 3) (NaN = none), chosen by alternation. LM starts
    from ``initial`` (N, 3) or dead reckoning from the prior. ``anchors``: fixes independent
    of the loop, poses (N, 3) and covariances (N, 3, 3) (NaN = none), the referee of the
    fixes (module docstring). Covariances come from gtsam.Marginals (NaN when
    ``compute_covariance`` is False; ``"last"``: the newest pose's only, the others NaN).
    ``first_step``: the drive's index of the first step (a window of a longer drive), for the
    odometry's startup noise (``odom.startup_steps``).
    """
    drive = _prepare(cfg, prior_pose, prior_cov_world, deltas, dt_s, fix_pose, fix_cov_world,
                     use_fix, initial, alternatives, anchors, first_step)  # fmt: skip
    n = len(drive.start)
    sol, choice, rounds, graph = _solve_from(cfg, drive, drive.start)
    inlier = _agreeing(cfg, drive, choice, sol.in_map())
    n_used = int((choice >= 0).sum())
    # the second start only where the first result leaves many fixes disagreeing with it
    if n_used and inlier.sum() < SECOND_START_BELOW_AGREEING * n_used:
        aligned = fix_aligned_start(drive.dead, drive.cand_pose[:, 0], drive.valid[:, 0])
        other = None if aligned is None else _solve_from(cfg, drive, aligned)
        if other is not None and other[3].error(other[0].values) < graph.error(sol.values):
            log.info("batch: the start aligned to the fixes gives the lower error")
            sol, choice, rounds, graph = other
            inlier = _agreeing(cfg, drive, choice, sol.in_map())
            n_used = int((choice >= 0).sum())
    ref = _referee(cfg, drive, sol)
    fallback = _too_few_agree(cfg, n_used, int(inlier.sum()))
    counted = (int(inlier.sum()), n_used, "fixes")  # what the fallback counted, for its log
    if ref.solution is not None and (ref.verdict == "anchors" or fallback):
        # the loop refuted (or its fixes too few to trust): the anchors' drive with the loop
        # fixes that agree with it (their nearest candidate), solved from it; the anchors then
        # decide whether any fix is worth keeping
        if ref.verdict == "loop":
            ref.verdict = "anchors"
        near = _nearest(drive, ref.solution.in_map())
        choice = np.where(_agreeing(cfg, drive, near, ref.solution.in_map()), near, -1)
        graph = _graph(cfg, drive, choice, anchors=drive.anchor_valid)
        sol = _optimise(cfg, drive, graph, ref.solution.poses, ref.solution.offset)
        inlier = _agreeing(cfg, drive, choice, sol.in_map())
        n_used, rounds = int((choice >= 0).sum()), 0
        agree = int(_anchors_agreeing(cfg, drive, sol.in_map()).sum())
        fallback = _too_few_agree(cfg, ref.n_anchors, agree)
        counted = (agree, ref.n_anchors, "anchors")
    if not fallback and cfg.fallback.refit_inliers and n_used:
        sol, choice, inlier, graph = _refit(cfg, drive, sol, choice, ref.verdict == "anchors")
    if fallback:
        log.warning("batch: only %d of %d %s agree with the result: odometry only", *counted)
        choice = np.full(n, -1)
        graph = _graph(cfg, drive, choice)
        sol = _optimise(cfg, drive, graph, drive.start)
    log.info("batch: %d frames, %d fixes, %d re-assignment rounds%s", n, int((choice >= 0).sum()),
             rounds, ", fallback to odometry" if fallback else "")  # fmt: skip
    covs = np.full((n, 3, 3), np.nan)
    if compute_covariance:
        marginals = gtsam.Marginals(graph, sol.values)
        ks = [n - 1] if compute_covariance == "last" else range(n)
        C_body = np.stack([marginals.marginalCovariance(X(k)) for k in ks])
        covs[list(ks)] = body_to_world_cov(C_body, sol.poses[list(ks), 2])
    n_anchor_in = int(_anchors_agreeing(cfg, drive, sol.in_map()).sum())
    offset = sol.offset
    if offset is None and cfg.map_bias.enabled:
        offset = np.zeros((len(sol.poses), 2))
    return BatchResult(sol.poses, covs, choice >= 0, choice, inlier, fallback, rounds, offset,
                       ref.verdict, ref.n_anchors, n_anchor_in, ref.inliers_of_loop,
                       int(drive.valid.any(1).sum()))  # fmt: skip


def smooth_batch(cfg: FusionConfig, *args: Any, **kwargs: Any) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve_batch` with the same arguments; returns only the poses (N, 3) and world
    covariances (N, 3, 3)."""
    res = solve_batch(cfg, *args, **kwargs)
    return res.poses, res.covs

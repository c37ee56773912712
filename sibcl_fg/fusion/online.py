"""Online fusion: iSAM2 over one ``gtsam.Pose2`` node X(k) per frame, frames added in order.

The graph has a Gaussian ``gtsam.PriorFactorPose2`` on X(0), one ``gtsam.BetweenFactorPose2``
per odometry step and one robust ``gtsam.PriorFactorPose2`` per accepted satellite fix. A
missing odometry step is bridged with a constant-velocity increment (the last valid step's
twist scaled by the time ratio, zero motion when there is none yet) with the wide
``cv_sigma_*`` noise. Each fix is gated against the prediction; a frame may offer alternative
fixes (the search's other modes): the one nearest the prediction is used (at a vague
prediction the first, unless it fails the gate); a lost estimate re-localizes only on a fix
that earlier gated fixes, carried by the odometry, agree with.

Covariances in and out are "world" covariances over (east_m, north_m, yaw_rad); gtsam's own
are over the body tangent, converted with :mod:`sibcl_fg.fusion.noise`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from .config import FusionConfig
from .graph import (
    as_array,
    bool_array,
    check_drive,
    check_robust,
    cv_bridge,
    fix_noise,
    gaussian,
    pose2,
    pose2_array,
)
from .noise import (
    body_to_world_cov,
    cv_step_covariance,
    fix_covariance,
    odom_step_covariance,
    position_sigma_m,
    step_to_factor_cov,
    world_to_body_cov,
)
from .se2 import adjoint, between, compose, inverse, wrap_rad

log = logging.getLogger(__name__)

VAGUE_PREDICTION_SIGMA_M = 2.0
"""m: above this predicted position sigma the first fix is preferred to the alternatives (the
nearest candidate is chosen below it)."""

FIX_REASONS = ("used", "failed", "no_fix", "low_quality", "cov_too_large", "gate", "non_finite")

Alternatives = tuple[np.ndarray, np.ndarray] | None
"""Alternative fixes of one frame: poses (K, 3) and world covariances (K, 3, 3)."""


@dataclass
class FixDecision:
    """What happened to one frame's satellite fix."""

    used: bool
    reason: str  # one of FIX_REASONS
    mahalanobis2: float  # squared Mahalanobis distance to the prediction; NaN when not computed
    hypothesis: int = 0  # the candidate used: 0 the first fix, k the k-th alternative


class OnlineSmoother:
    """iSAM2 over gtsam.Pose2 nodes X(k); frames are added in order.

    Per frame: :meth:`predict` (odometry or a bridge; adds node k) then :meth:`correct` (gates
    the fix, adds it, runs one iSAM2 update). Frame 0 (added by the constructor with its prior)
    takes a :meth:`correct` too; a :meth:`predict` right after the constructor first corrects
    frame 0 without a fix. ``first_frame``: the drive's index of node 0 (a smoother restarted
    mid-drive), for the odometry's startup noise (``odom.startup_steps``).
    """

    def __init__(
        self,
        cfg: FusionConfig,
        prior_pose: np.ndarray,
        prior_cov_world: np.ndarray,
        first_frame: int = 0,
    ):
        check_robust(cfg.fix)
        self.cfg = cfg
        self._first_frame = int(first_frame)
        T_prior = as_array("prior_pose", prior_pose, (3,))
        C_prior = as_array("prior_cov_world", prior_cov_world, (3, 3))
        if not (np.isfinite(T_prior).all() and np.isfinite(C_prior).all()):
            raise ValueError("prior_pose and prior_cov_world must be finite")
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.isam_relinearize_threshold)
        params.relinearizeSkip = cfg.isam_relinearize_skip
        self._isam = gtsam.ISAM2(params)
        self._graph = gtsam.NonlinearFactorGraph()  # every factor passed to iSAM2 so far
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._cv_cov = cv_step_covariance(cfg.odom)
        self._k = 0
        self._new_factors.add(
            gtsam.PriorFactorPose2(
                X(0), pose2(T_prior), gaussian(world_to_body_cov(C_prior, T_prior[2]))
            )
        )
        self._new_values.insert(X(0), pose2(T_prior))
        self._pending = True  # node k awaits its correct()
        self._pred_pose, self._pred_cov_world = T_prior.copy(), C_prior.copy()
        self._cache: tuple[np.ndarray, np.ndarray] | None = None  # newest (pose, body cov)
        self._last_delta: np.ndarray | None = None
        self._last_dt_s = math.nan
        self._n_bridged = 0
        self._n_gated_run = 0
        # re-localizing: fixes bypass the gate with a plain Gaussian noise (no kernel) until one
        # passes the gate again
        self._relocalize = False
        # the gated frames of the current run: (pose from the odometry then, candidates (M, 3))
        self._gated: list[tuple[np.ndarray, np.ndarray]] = []
        self._confirmed = False  # a fix was used (fix.confirm_first)
        self._decisions: list[FixDecision] = []

    # ---- properties ---------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Number of nodes added so far."""
        return self._k + 1

    @property
    def n_bridged(self) -> int:
        """Number of odometry steps bridged with constant velocity."""
        return self._n_bridged

    @property
    def decisions(self) -> list[FixDecision]:
        """One decision per corrected frame, in order."""
        return self._decisions

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """All factors of the corrected frames (for :func:`smooth_batch`-style re-solving)."""
        return self._graph

    @property
    def initial(self) -> gtsam.Values:
        """The current online estimates of all nodes (a good start for batch LM)."""
        values = self._isam.calculateEstimate() if self._isam.size() else gtsam.Values()
        if self._pending:
            values.insert(X(self._k), pose2(self._pred_pose))
        return values

    # ---- per frame ----------------------------------------------------------------------
    def _newest_body(self) -> tuple[np.ndarray, np.ndarray]:
        """Estimate and body-tangent marginal of the newest updated node (cached)."""
        if self._cache is None:
            key = X(self._k)
            pose = pose2_array(self._isam.calculateEstimatePose2(key))
            self._cache = (pose, np.asarray(self._isam.marginalCovariance(key)))
        return self._cache

    def predict(self, delta: np.ndarray | None, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Add node k+1 from odometry ``delta`` (dx_m, dy_m, dyaw_rad; body frame of node k) or,
        when ``delta`` is None or not finite, a constant-velocity bridge over ``dt_s`` (s).

        Returns the predicted pose (3,) and its world covariance (3, 3): the marginal of node k
        propagated through the step with the exact Pose2 adjoint plus the step noise.
        """
        if self._pending:
            if self._k > 0:
                raise RuntimeError("predict() called twice without correct() in between")
            self.correct(None, None)  # frame 0 without a fix
        d = None if delta is None else as_array("delta", delta, (3,))
        if d is None or not np.isfinite(d).all():
            d = cv_bridge(self._last_delta, self._last_dt_s, float(dt_s))
            C_step = self._cv_cov
            self._n_bridged += 1
        else:
            C_step = odom_step_covariance(d, self.cfg.odom, self._first_frame + self._k)
            self._last_delta, self._last_dt_s = d.copy(), float(dt_s)
        T_prev, C_prev_body = self._newest_body()
        # X_k = X_prev Exp(xi) Exp(n) D = X_prev D Exp(Ad(D^-1) (xi + n)) to first order
        Ad = adjoint(inverse(d))
        C_pred_body = Ad @ (C_prev_body + C_step) @ Ad.T
        T_pred = compose(T_prev, d)
        self._k += 1
        self._new_factors.add(
            gtsam.BetweenFactorPose2(
                X(self._k - 1), X(self._k), pose2(d), gaussian(step_to_factor_cov(d, C_step))
            )
        )
        self._new_values.insert(X(self._k), pose2(T_pred))
        self._pending = True
        self._pred_pose = T_pred
        self._pred_cov_world = body_to_world_cov(C_pred_body, T_pred[2])
        return T_pred.copy(), self._pred_cov_world.copy()

    def _candidates(
        self, fix_pose: np.ndarray, fix_cov_world: np.ndarray | None, alternatives: Alternatives
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The finite candidates (pose, floored world covariance) of one frame's fix, the first
        fix first, then its alternatives; those over ``max_sigma_m`` are left out."""
        fcfg = self.cfg.fix
        poses = [as_array("fix_pose", fix_pose, (3,))]
        covs = [None if fix_cov_world is None else as_array("fix_cov_world", fix_cov_world, (3, 3))]
        if alternatives is not None:
            alt_poses = as_array("alternative poses", alternatives[0], (None, 3))
            poses += list(alt_poses)
            covs += list(as_array("alternative covariances", alternatives[1],
                                  (len(alt_poses), 3, 3)))  # fmt: skip
        out = []
        for T, C_raw in zip(poses, covs, strict=True):
            if C_raw is None or not (np.isfinite(T).all() and np.isfinite(C_raw).all()):
                out.append(None)
                continue
            C = fix_covariance(C_raw, fcfg)
            ok = np.isfinite(C).all() and position_sigma_m(C) <= fcfg.max_sigma_m
            out.append((T, C) if ok else None)
        return out

    def _mahalanobis2(self, T_fix: np.ndarray, C_fix: np.ndarray) -> float:
        """Squared Mahalanobis distance of a fix to the prediction (under C_pred + C_fix)."""
        r = T_fix - self._pred_pose
        r[2] = wrap_rad(r[2])
        try:
            return float(r @ np.linalg.solve(self._pred_cov_world + C_fix, r))
        except np.linalg.LinAlgError:
            return math.nan

    def _decide(
        self,
        fix_pose: np.ndarray | None,
        fix_cov_world: np.ndarray | None,
        failed: bool,
        quality: float = 1.0,
        alternatives: Alternatives = None,
        logits: np.ndarray | None = None,
    ) -> tuple[FixDecision, np.ndarray | None, np.ndarray | None]:
        """The gate: (decision, pose, floored world covariance) in the documented order."""
        fcfg = self.cfg.fix
        if fix_pose is None:
            return FixDecision(False, "no_fix", math.nan), None, None
        if failed:
            return FixDecision(False, "failed", math.nan), None, None
        if fcfg.min_quality > 0 and not quality >= fcfg.min_quality:  # NaN: low too
            return FixDecision(False, "low_quality", math.nan), None, None
        cands = self._candidates(fix_pose, fix_cov_world, alternatives)
        if cands[0] is None and all(c is None for c in cands):
            T0 = as_array("fix_pose", fix_pose, (3,))
            C0 = None if fix_cov_world is None else fix_covariance(fix_cov_world, fcfg)
            finite = C0 is not None and np.isfinite(T0).all() and np.isfinite(C0).all()
            return (
                FixDecision(False, "cov_too_large" if finite else "non_finite", math.nan),
                None,
                None,
            )
        m2 = np.array([math.inf if c is None else self._mahalanobis2(*c) for c in cands])
        m2 = np.where(np.isfinite(m2), m2, math.inf)
        pred_sigma_m = position_sigma_m(self._pred_cov_world)
        gating = pred_sigma_m <= fcfg.gate_max_sigma_m
        # at a vague prediction (frame 0's box prior) the candidate nearest it is no better
        # than any other: the search's best mode, unless the gate rules it out
        vague = pred_sigma_m > VAGUE_PREDICTION_SIGMA_M
        first_ok = cands[0] is not None and vague and (not gating or m2[0] <= fcfg.gate_chi2)
        best = 0 if first_ok else self._nearest(m2, logits)
        if not math.isfinite(m2[best]):
            return FixDecision(False, "non_finite", math.nan), None, None
        T_fix, C_fix = cands[best]
        if fcfg.confirm_first > 0 and not self._confirmed:
            chosen = self._consensus(cands, fcfg.confirm_first)
            if chosen is None:
                self._remember_gated(cands)
                return FixDecision(False, "unconfirmed", float(m2[best])), None, None
            self._confirmed = True
            self._gated.clear()
            return FixDecision(True, "used", float(m2[chosen]), chosen), *cands[chosen]
        if not gating or m2[best] <= fcfg.gate_chi2:
            self._relocalize = False
            self._gated.clear()
            return FixDecision(True, "used", float(m2[best]), best), T_fix, C_fix
        if self._relocalize:  # re-localized lately: no gate until a fix passes it again
            return FixDecision(True, "used", float(m2[best]), best), T_fix, C_fix
        lost = fcfg.gate_reset_after > 0 and self._n_gated_run >= fcfg.gate_reset_after
        chosen = self._consensus(cands) if lost else None
        self._remember_gated(cands)
        if chosen is None:
            return FixDecision(False, "gate", float(m2[best])), None, None
        log.warning("frame %d: %d fixes gated in a row: re-localizing (m2 %.1f)",
                    self._k, self._n_gated_run, m2[chosen])  # fmt: skip
        self._relocalize = True
        self._gated.clear()
        T_fix, C_fix = cands[chosen]
        return FixDecision(True, "used", float(m2[chosen]), chosen), T_fix, C_fix

    def _nearest(self, m2: np.ndarray, logits: np.ndarray | None) -> int:
        """The candidate nearest the prediction: the smallest Mahalanobis^2, or with
        ``hypotheses.logit_weight`` and the candidates' search logits the largest
        ``weight * logit - m2 / 2`` (a candidate without a finite logit: by m2 alone, as the
        weakest mode)."""
        w = self.cfg.hypotheses.logit_weight
        if not w or logits is None or len(logits) != len(m2):
            return int(np.argmin(m2))
        lg = np.asarray(logits, np.float64)
        ok = np.isfinite(lg)
        if not ok.any():
            return int(np.argmin(m2))
        lg = np.where(ok, lg, lg[ok].min())
        score = np.where(np.isfinite(m2), w * lg - 0.5 * m2, -math.inf)
        return int(np.argmax(score))

    def _remember_gated(self, cands: list[tuple[np.ndarray, np.ndarray] | None]) -> None:
        """Keep a gated frame's candidates with the pose the odometry gives it now."""
        poses = np.array([c[0] for c in cands if c is not None])
        self._gated.append((self._pred_pose.copy(), poses))
        del self._gated[: -self.cfg.hypotheses.relocalize_window]

    def _consensus(
        self, cands: list[tuple[np.ndarray, np.ndarray] | None], min_support: int | None = None
    ) -> int | None:
        """Index of the candidate that the most remembered gated fixes agree with (carried to
        this frame by the odometry between them), or None below ``min_support`` (default
        ``relocalize_min_support``)."""
        hcfg = self.cfg.hypotheses
        if min_support is None:
            min_support = hcfg.relocalize_min_support
        if not self._gated:
            return None if min_support > 0 else 0
        carried = []  # every remembered candidate carried to this frame: (M, 3)
        for T_then, poses in self._gated:
            rel = between(T_then, self._pred_pose)
            carried.append(compose(poses, np.broadcast_to(rel, poses.shape)))
        carried_all = np.concatenate(carried, 0)
        frame_of = np.concatenate([np.full(len(c), i) for i, c in enumerate(carried)])
        support = np.full(len(cands), -1)
        for i, c in enumerate(cands):
            if c is None:
                continue
            d = carried_all - c[0]
            near = (np.hypot(d[:, 0], d[:, 1]) <= hcfg.relocalize_radius_m) & (
                np.abs(wrap_rad(d[:, 2])) <= math.radians(hcfg.relocalize_yaw_deg)
            )
            support[i] = len(np.unique(frame_of[near]))  # frames, not candidates
        best = int(np.argmax(support))
        return best if support[best] >= min_support else None

    def correct(
        self,
        fix_pose: np.ndarray | None,
        fix_cov_world: np.ndarray | None,
        failed: bool = False,
        quality: float = 1.0,
        alternatives: Alternatives = None,
        logits: np.ndarray | None = None,
    ) -> FixDecision:
        """Gate the fix of the newest node, add it if accepted, run one iSAM2 update.

        Order of the checks: ``no_fix`` (``fix_pose`` None), ``failed``, ``low_quality``
        (``quality`` below ``fix.min_quality``), ``non_finite``,
        ``cov_too_large`` (after :func:`fix_covariance`), ``gate`` (Mahalanobis^2 of fix -
        prediction under C_pred + C_fix above ``gate_chi2``, unless the predicted position sigma
        exceeds ``gate_max_sigma_m``). ``alternatives``: the other modes of the frame's search,
        poses (K, 3) and world covariances (K, 3, 3); the candidate nearest the prediction is
        gated and used (``FixDecision.hypothesis``), but at a prediction vaguer than
        :data:`VAGUE_PREDICTION_SIGMA_M` the first fix when it passes the gate. Once
        ``fix.gate_reset_after`` fixes in a row were gated, a candidate re-localizes the
        estimate only when enough of the gated fixes before it agree with it
        (``hypotheses.relocalize_min_support``). ``logits``: the search logits of the fix and
        its alternatives, (1 + K,), for ``hypotheses.logit_weight``. Call once after every
        :meth:`predict`.
        """
        if not self._pending:
            raise RuntimeError("correct() called without a predict() before it")
        decision, T_fix, C_fix = self._decide(fix_pose, fix_cov_world, bool(failed),
                                              float(quality), alternatives, logits)  # fmt: skip
        if decision.used:
            # linearise the new node at the Gaussian (Kalman) fusion of prediction and fix: at
            # a vague prediction the fix residual would be many sigmas and the robust kernel
            # would all but ignore the fix in this one update
            r = T_fix - self._pred_pose
            r[2] = wrap_rad(r[2])
            K = np.linalg.solve(self._pred_cov_world + C_fix, self._pred_cov_world).T
            T_init = self._pred_pose + K @ r
            T_init[2] = wrap_rad(T_init[2])
            self._new_values.update(X(self._k), pose2(T_init))
            C_body = world_to_body_cov(C_fix, T_fix[2])
            if self._relocalize:
                noise = gaussian(C_body)
            else:  # the factor's covariance inflated for the fixes' correlated errors
                noise = fix_noise(C_body, self.cfg.fix, inflation=self.cfg.fix.online_inflation)
            self._new_factors.add(gtsam.PriorFactorPose2(X(self._k), pose2(T_fix), noise))
        # a failed or missing fix in between does not end a run of gated ones
        if decision.used:
            self._n_gated_run = 0
        elif decision.reason == "gate":
            self._n_gated_run += 1
        self._isam.update(self._new_factors, self._new_values)
        self._graph.push_back(self._new_factors)
        # fresh containers: iSAM2 keeps what it was given, re-adding would duplicate factors
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._pending = False
        self._cache = None
        self._decisions.append(decision)
        return decision

    # ---- read out -----------------------------------------------------------------------
    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Pose (3,) and world covariance (3, 3) of the newest node (its prediction while it
        awaits :meth:`correct`)."""
        if self._pending:
            return self._pred_pose.copy(), self._pred_cov_world.copy()
        pose, C_body = self._newest_body()
        return pose.copy(), body_to_world_cov(C_body, pose[2])

    def trajectory(self) -> np.ndarray:
        """Current estimates (K, 3) of all nodes (smoothed by iSAM2, not causal)."""
        rows = []
        if self._isam.size():
            rows.append(np.asarray(gtsam.utilities.extractPose2(self._isam.calculateEstimate())))
        if self._pending:
            rows.append(self._pred_pose[None])
        return np.concatenate(rows, 0).reshape(-1, 3)


def smooth_online(
    cfg: FusionConfig,
    prior_pose: np.ndarray,
    prior_cov_world: np.ndarray,
    deltas: np.ndarray,
    dt_s: np.ndarray,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
    fix_failed: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, list[FixDecision]]:
    """Run :class:`OnlineSmoother` over a drive (same arrays as :func:`smooth_batch`, plus
    ``fix_failed`` (N,) bool). Returns the causal estimates (N, 3) (each from the past only),
    their world covariances (N, 3, 3) and the per-frame fix decisions."""
    T_prior, C_prior, deltas, dt_s, fix_pose, fix_cov_world = check_drive(
        prior_pose, prior_cov_world, deltas, dt_s, fix_pose, fix_cov_world
    )
    n = len(fix_pose)
    fix_failed = bool_array("fix_failed", fix_failed, n)
    has_fix = np.isfinite(fix_pose).any(-1) | fix_failed  # a failed fix is reported as failed
    smoother = OnlineSmoother(cfg, T_prior, C_prior)
    poses, covs = np.empty((n, 3)), np.empty((n, 3, 3))
    for k in range(n):
        if k > 0:
            row = deltas[k - 1]
            smoother.predict(row if np.isfinite(row).all() else None, float(dt_s[k - 1]))
        smoother.correct(
            fix_pose[k] if has_fix[k] else None, fix_cov_world[k], failed=bool(fix_failed[k])
        )
        poses[k], covs[k] = smoother.estimate()
    log.info(
        "online: %d frames, %d fixes used, %d bridged steps",
        n,
        sum(d.used for d in smoother.decisions),
        smoother.n_bridged,
    )
    return poses, covs, smoother.decisions

"""GTSAM pose-graph fusion of odometry and satellite fixes: online (iSAM2) and offline (LM).

The graph has one ``gtsam.Pose2`` node X(k) per frame (the vehicle / IMU pose (east, north,
yaw) in the local ENU frame), a Gaussian ``gtsam.PriorFactorPose2`` on X(0), one
``gtsam.BetweenFactorPose2`` per odometry step and one robust ``gtsam.PriorFactorPose2`` per
accepted satellite fix. Only built-in factors are used (a ``gtsam.CustomFactor`` is ~70x slower
inside the optimisers). A missing odometry step is bridged with a constant-velocity increment:
the last valid step's twist scaled by the time ratio (zero motion when there is none yet), with
the wide ``cv_sigma_*`` noise.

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

from .config import FixConfig, FusionConfig
from .noise import (
    body_to_world_cov,
    cv_step_covariance,
    fix_covariance,
    odom_step_covariance,
    position_sigma_m,
    step_to_factor_cov,
    world_to_body_cov,
)
from .se2 import adjoint, compose, dead_reckon, inverse, scale_twist, wrap_rad

log = logging.getLogger(__name__)

FIX_REASONS = ("used", "failed", "no_fix", "low_quality", "cov_too_large", "gate", "non_finite")
ROBUST_KERNELS = ("cauchy", "huber", "none")


@dataclass
class FixDecision:
    """What happened to one frame's satellite fix."""

    used: bool
    reason: str  # one of FIX_REASONS
    mahalanobis2: float  # squared Mahalanobis distance to the prediction; NaN when not computed


# ---- helpers ---------------------------------------------------------------------------------
def _array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float array of ``shape`` (None = any length), else a ValueError."""
    arr = np.asarray(value, dtype=float)
    ok = arr.ndim == len(shape) and all(
        s is None or s == a for s, a in zip(shape, arr.shape, strict=True)
    )
    if not ok:
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    return arr


def _pose2(T: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(T[0]), float(T[1]), float(T[2]))


def _pose2_array(pose: gtsam.Pose2) -> np.ndarray:
    return np.array([pose.x(), pose.y(), pose.theta()])


def _gaussian(cov_body: np.ndarray) -> gtsam.noiseModel.Gaussian:
    return gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(cov_body, dtype=float))


def _check_robust(cfg: FixConfig) -> None:
    if cfg.robust not in ROBUST_KERNELS:
        raise ValueError(f"fix.robust must be one of {ROBUST_KERNELS}, got {cfg.robust!r}")


def _fix_noise(cov_body: np.ndarray, cfg: FixConfig) -> gtsam.noiseModel.Base:
    """Gaussian noise of a fix wrapped in the configured M-estimator (width in sigmas)."""
    base = _gaussian(cov_body)
    if cfg.robust == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(cfg.robust_k)
    elif cfg.robust == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(cfg.robust_k)
    else:
        return base
    return gtsam.noiseModel.Robust.Create(kernel, base)


def bridge_deltas(deltas: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fill missing odometry steps (rows with a NaN) with the constant-velocity bridge.

    Each missing row k takes the last valid row j < k, its twist scaled by dt_s[k] / dt_s[j]
    (ratio 1 if either dt is not a positive finite number), or zero motion if there is none.
    Returns the filled deltas (N-1, 3) and the mask of bridged rows (N-1,).
    """
    deltas = np.asarray(deltas, dtype=float)
    dt_s = np.asarray(dt_s, dtype=float)
    valid = np.isfinite(deltas).all(-1)
    idx = np.where(valid, np.arange(len(deltas)), -1)
    last = np.maximum.accumulate(idx)  # last valid row at or before k
    bridged = ~valid
    has_last = last >= 0
    src = np.where(has_last, last, 0)
    dt_last = dt_s[src]
    ok_dt = np.isfinite(dt_s) & (dt_s > 0) & np.isfinite(dt_last) & (dt_last > 0)
    ratio = np.where(ok_dt, dt_s / np.where(ok_dt, dt_last, 1.0), 1.0)
    source = np.where(has_last[:, None], deltas[src], 0.0)
    filled = np.where(bridged[:, None], scale_twist(np.nan_to_num(source), ratio), deltas)
    return filled, bridged


def _cv_bridge(last_delta: np.ndarray | None, last_dt_s: float, dt_s: float) -> np.ndarray:
    """One constant-velocity bridge (3,), the same rule as :func:`bridge_deltas`."""
    if last_delta is None:
        return np.zeros(3)
    ok = all(math.isfinite(t) and t > 0 for t in (last_dt_s, dt_s))
    return scale_twist(last_delta, dt_s / last_dt_s if ok else 1.0)


# ---- online ----------------------------------------------------------------------------------
class OnlineSmoother:
    """iSAM2 over gtsam.Pose2 nodes X(k); frames are added in order.

    Per frame: :meth:`predict` (odometry or a bridge; adds node k) then :meth:`correct` (gates
    the fix, adds it, runs one iSAM2 update). Frame 0 (added by the constructor with its prior)
    takes a :meth:`correct` too; a :meth:`predict` right after the constructor first corrects
    frame 0 without a fix.
    """

    def __init__(self, cfg: FusionConfig, prior_pose: np.ndarray, prior_cov_world: np.ndarray):
        _check_robust(cfg.fix)
        self.cfg = cfg
        T_prior = _array("prior_pose", prior_pose, (3,))
        C_prior = _array("prior_cov_world", prior_cov_world, (3, 3))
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
                X(0), _pose2(T_prior), _gaussian(world_to_body_cov(C_prior, T_prior[2]))
            )
        )
        self._new_values.insert(X(0), _pose2(T_prior))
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
            values.insert(X(self._k), _pose2(self._pred_pose))
        return values

    # ---- per frame ----------------------------------------------------------------------
    def _newest_body(self) -> tuple[np.ndarray, np.ndarray]:
        """Estimate and body-tangent marginal of the newest updated node (cached)."""
        if self._cache is None:
            key = X(self._k)
            pose = _pose2_array(self._isam.calculateEstimatePose2(key))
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
        d = None if delta is None else _array("delta", delta, (3,))
        if d is None or not np.isfinite(d).all():
            d = _cv_bridge(self._last_delta, self._last_dt_s, float(dt_s))
            C_step = self._cv_cov
            self._n_bridged += 1
        else:
            C_step = odom_step_covariance(d, self.cfg.odom)
            self._last_delta, self._last_dt_s = d.copy(), float(dt_s)
        T_prev, C_prev_body = self._newest_body()
        # X_k = X_prev Exp(xi) Exp(n) D = X_prev D Exp(Ad(D^-1) (xi + n)) to first order
        Ad = adjoint(inverse(d))
        C_pred_body = Ad @ (C_prev_body + C_step) @ Ad.T
        T_pred = compose(T_prev, d)
        self._k += 1
        self._new_factors.add(
            gtsam.BetweenFactorPose2(
                X(self._k - 1), X(self._k), _pose2(d), _gaussian(step_to_factor_cov(d, C_step))
            )
        )
        self._new_values.insert(X(self._k), _pose2(T_pred))
        self._pending = True
        self._pred_pose = T_pred
        self._pred_cov_world = body_to_world_cov(C_pred_body, T_pred[2])
        return T_pred.copy(), self._pred_cov_world.copy()

    def _decide(
        self,
        fix_pose: np.ndarray | None,
        fix_cov_world: np.ndarray | None,
        failed: bool,
        quality: float = 1.0,
    ) -> tuple[FixDecision, np.ndarray | None, np.ndarray | None]:
        """The gate: (decision, pose, floored world covariance) in the documented order."""
        fcfg = self.cfg.fix
        if fix_pose is None:
            return FixDecision(False, "no_fix", math.nan), None, None
        if failed:
            return FixDecision(False, "failed", math.nan), None, None
        if fcfg.min_quality > 0 and not quality >= fcfg.min_quality:  # NaN: low too
            return FixDecision(False, "low_quality", math.nan), None, None
        T_fix = _array("fix_pose", fix_pose, (3,))
        if fix_cov_world is None:
            return FixDecision(False, "non_finite", math.nan), None, None
        C_raw = _array("fix_cov_world", fix_cov_world, (3, 3))
        if not (np.isfinite(T_fix).all() and np.isfinite(C_raw).all()):
            return FixDecision(False, "non_finite", math.nan), None, None
        C_fix = fix_covariance(C_raw, fcfg)
        if not np.isfinite(C_fix).all():
            return FixDecision(False, "non_finite", math.nan), None, None
        if position_sigma_m(C_fix) > fcfg.max_sigma_m:
            return FixDecision(False, "cov_too_large", math.nan), None, None
        r = T_fix - self._pred_pose
        r[2] = wrap_rad(r[2])
        S = self._pred_cov_world + C_fix
        try:
            m2 = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError:
            return FixDecision(False, "non_finite", math.nan), None, None
        gating = position_sigma_m(self._pred_cov_world) <= fcfg.gate_max_sigma_m
        if gating and m2 > fcfg.gate_chi2:
            lost = fcfg.gate_reset_after > 0 and self._n_gated_run >= fcfg.gate_reset_after
            if not (lost or self._relocalize):
                return FixDecision(False, "gate", m2), None, None
            if not self._relocalize:
                log.warning("frame %d: %d fixes gated in a row: re-localizing (m2 %.1f)",
                            self._k, self._n_gated_run, m2)  # fmt: skip
            self._relocalize = True  # until a fix passes the gate again
        else:
            self._relocalize = False
        return FixDecision(True, "used", m2), T_fix, C_fix

    def correct(
        self,
        fix_pose: np.ndarray | None,
        fix_cov_world: np.ndarray | None,
        failed: bool = False,
        quality: float = 1.0,
    ) -> FixDecision:
        """Gate the fix of the newest node, add it if accepted, run one iSAM2 update.

        Order of the checks: ``no_fix`` (``fix_pose`` None), ``failed``, ``low_quality``
        (``quality`` below ``fix.min_quality``), ``non_finite``,
        ``cov_too_large`` (after :func:`fix_covariance`), ``gate`` (Mahalanobis^2 of fix -
        prediction under C_pred + C_fix above ``gate_chi2``, unless the predicted position sigma
        exceeds ``gate_max_sigma_m``). Call once after every :meth:`predict`.
        """
        if not self._pending:
            raise RuntimeError("correct() called without a predict() before it")
        decision, T_fix, C_fix = self._decide(fix_pose, fix_cov_world, bool(failed),
                                              float(quality))  # fmt: skip
        if decision.used:
            # linearise the new node at the Gaussian (Kalman) fusion of prediction and fix: at
            # a vague prediction the fix residual would be many sigmas and the robust kernel
            # would all but ignore the fix in this one update
            r = T_fix - self._pred_pose
            r[2] = wrap_rad(r[2])
            K = np.linalg.solve(self._pred_cov_world + C_fix, self._pred_cov_world).T
            T_init = self._pred_pose + K @ r
            T_init[2] = wrap_rad(T_init[2])
            self._new_values.update(X(self._k), _pose2(T_init))
            C_body = world_to_body_cov(C_fix, T_fix[2])
            noise = _gaussian(C_body) if self._relocalize else _fix_noise(C_body, self.cfg.fix)
            self._new_factors.add(gtsam.PriorFactorPose2(X(self._k), _pose2(T_fix), noise))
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


# ---- drives ----------------------------------------------------------------------------------
def _check_drive(
    prior_pose: np.ndarray,
    prior_cov_world: np.ndarray,
    deltas: np.ndarray,
    dt_s: np.ndarray,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Validate the arrays of a drive of N frames; ValueError naming the argument."""
    fix_pose = _array("fix_pose", fix_pose, (None, 3))
    n = len(fix_pose)
    if n < 2:
        raise ValueError(f"a drive needs at least 2 frames, got {n}")
    return (
        _array("prior_pose", prior_pose, (3,)),
        _array("prior_cov_world", prior_cov_world, (3, 3)),
        _array("deltas", deltas, (n - 1, 3)),
        _array("dt_s", dt_s, (n - 1,)),
        fix_pose,
        _array("fix_cov_world", fix_cov_world, (n, 3, 3)),
    )


def _bool_array(name: str, value: np.ndarray, n: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr.astype(bool)


def smooth_batch(
    cfg: FusionConfig,
    prior_pose: np.ndarray,
    prior_cov_world: np.ndarray,
    deltas: np.ndarray,
    dt_s: np.ndarray,
    fix_pose: np.ndarray,
    fix_cov_world: np.ndarray,
    use_fix: np.ndarray,
    initial: np.ndarray | None = None,
    compute_covariance: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Offline smoothing of a whole drive of N frames with Levenberg-Marquardt.

    ``deltas`` (N-1, 3) are odometry steps (NaN rows = missing, bridged like online),
    ``dt_s`` (N-1,) their durations, ``fix_pose`` (N, 3) fixes (NaN rows = none),
    ``fix_cov_world`` (N, 3, 3) their solver covariances, ``use_fix`` (N,) which to add (e.g.
    the online decisions); fixes whose floored covariance is not finite or exceeds
    ``max_sigma_m`` are left out as online. LM starts from ``initial`` (N, 3) or dead reckoning
    from the prior. Returns poses (N, 3) and world covariances (N, 3, 3) (from gtsam.Marginals;
    NaN when ``compute_covariance`` is False).
    """
    _check_robust(cfg.fix)
    T_prior, C_prior, deltas, dt_s, fix_pose, fix_cov_world = _check_drive(
        prior_pose, prior_cov_world, deltas, dt_s, fix_pose, fix_cov_world
    )
    n = len(fix_pose)
    use_fix = _bool_array("use_fix", use_fix, n)
    filled, bridged = bridge_deltas(deltas, dt_s)
    C_step = np.where(
        bridged[:, None, None], cv_step_covariance(cfg.odom), odom_step_covariance(filled, cfg.odom)
    )
    C_factor = step_to_factor_cov(filled, C_step)
    C_fix = fix_covariance(fix_cov_world, cfg.fix)
    ok = use_fix & np.isfinite(fix_pose).all(-1) & np.isfinite(C_fix).all((-1, -2))
    ok &= np.nan_to_num(position_sigma_m(C_fix), nan=np.inf) <= cfg.fix.max_sigma_m
    yaw_fix = np.where(ok, fix_pose[:, 2], 0.0)
    C_fix_body = world_to_body_cov(np.where(ok[:, None, None], C_fix, np.eye(3)), yaw_fix)

    graph = gtsam.NonlinearFactorGraph()
    graph.add(
        gtsam.PriorFactorPose2(
            X(0), _pose2(T_prior), _gaussian(world_to_body_cov(C_prior, T_prior[2]))
        )
    )
    for k in range(n - 1):
        graph.add(
            gtsam.BetweenFactorPose2(X(k), X(k + 1), _pose2(filled[k]), _gaussian(C_factor[k]))
        )
    for k in np.flatnonzero(ok):
        graph.add(
            gtsam.PriorFactorPose2(
                X(int(k)), _pose2(fix_pose[k]), _fix_noise(C_fix_body[k], cfg.fix)
            )
        )

    start = dead_reckon(T_prior, filled) if initial is None else _array("initial", initial, (n, 3))
    values = gtsam.Values()
    for k in range(n):
        values.insert(X(k), _pose2(start[k]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    poses = np.asarray(gtsam.utilities.extractPose2(result), dtype=float).reshape(n, 3)
    log.info(
        "batch: %d frames, %d fixes, %d bridged steps, error %.3g -> %.3g",
        n,
        int(ok.sum()),
        int(bridged.sum()),
        graph.error(values),
        graph.error(result),
    )
    if not compute_covariance:
        return poses, np.full((n, 3, 3), np.nan)
    marginals = gtsam.Marginals(graph, result)
    C_body = np.stack([marginals.marginalCovariance(X(k)) for k in range(n)])
    return poses, body_to_world_cov(C_body, poses[:, 2])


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
    T_prior, C_prior, deltas, dt_s, fix_pose, fix_cov_world = _check_drive(
        prior_pose, prior_cov_world, deltas, dt_s, fix_pose, fix_cov_world
    )
    n = len(fix_pose)
    fix_failed = _bool_array("fix_failed", fix_failed, n)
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

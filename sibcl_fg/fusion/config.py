"""Config dataclasses of the GTSAM fusion back end (odometry noise, satellite fixes, iSAM2).

Loaded from YAML by :func:`sibcl_fg.config.from_dict` with strict keys; angles are degrees
here (I/O) and converted to radians where they are used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

ROBUST_KERNELS = ("cauchy", "huber", "gm", "none")
"""The M-estimators a fix's noise model can be wrapped in (``fix.robust``)."""


@dataclass
class OdomNoiseConfig:
    """Sigma of one odometry step, in the body frame of the earlier pose (sigmas add up)."""

    sigma_xy_m: float = 0.02  # m, constant part per step
    sigma_xy_per_m: float = 0.01  # m per m travelled in the step
    sigma_yaw_deg: float = 0.05  # deg, constant part
    sigma_yaw_per_deg: float = 0.02  # deg per deg turned
    sigma_yaw_per_m: float = 0.01  # deg per m travelled
    cv_sigma_xy_m: float = 2.0  # m, constant-velocity bridge of a missing odometry step
    cv_sigma_yaw_deg: float = 5.0  # deg, same
    # KISS-ICP's first steps of a drive (its local map holds a scan or two, its motion model
    # starts at rest) are off by up to 0.6 m forward on the synthetic drives, ten times its
    # later steps: the first startup_steps steps get startup_sigma_xy_m more (0: none; 8 makes
    # the steps' NEES consistent but let the first, biased fixes pull the first frames: the
    # offline p95 of the validation drives 0.79 -> 1.38 m downtown, 0.55 -> 1.28 m rural)
    startup_steps: int = 0
    startup_sigma_xy_m: float = 0.3  # m

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        # a zero sigma is an infinitely certain step: gtsam's information matrix would be inf
        for key in ("sigma_xy_m", "sigma_yaw_deg", "cv_sigma_xy_m", "cv_sigma_yaw_deg"):
            check_range(key, getattr(self, key), gt=0)
        for key in ("sigma_xy_per_m", "sigma_yaw_per_deg", "sigma_yaw_per_m"):
            check_range(key, getattr(self, key), ge=0)
        check_range("startup_steps", self.startup_steps, ge=0, le=100_000)
        check_range("startup_sigma_xy_m", self.startup_sigma_xy_m, ge=0, le=100)


@dataclass
class FixConfig:
    """How per-frame satellite fixes (pose + solver covariance) enter the graph."""

    cov_scale: float = 1.0  # unitless, multiplies the solver covariance (fit with fit_cov_scale)
    # unitless, the loop fixes' factors only: their covariance times this. A fix's error is
    # shared by its neighbours (integrated autocorrelation time of the fix errors 4-28 frames
    # on the validation drives, thirteenth session): as independent factors a run of fixes
    # with one bias outweighs the odometry. The gates and agreement tests keep cov_scale alone.
    # None: the model calibration's "factor_inflation" (1 without one)
    factor_inflation: float | None = None
    # unitless, the same for the online pass's fix factors alone (iSAM2; the batch and the
    # causal rebatch keep factor_inflation): a filter has no later fixes to average, and
    # weaker fixes leave a wrong start later. None: factor_inflation
    online_factor_inflation: float | None = None
    min_sigma_m: float = 0.05  # m, floor of each position sigma
    min_sigma_yaw_deg: float = 0.1  # deg, floor of the yaw sigma
    max_sigma_m: float = 5.0  # m, fixes with a larger position sigma are rejected
    # cauchy | huber | gm | none, the online pass's kernel. gm (Geman-McClure): a fix's cost
    # is bounded, so a run of consistent wrong fixes (a repeated block) is dropped rather than
    # met halfway by bending the odometry; online it let rural 203's p95 grow 4.9 -> 12.7 m
    robust: str = "cauchy"
    # the batch's kernel (fusion.batch, also the online pass's causal rebatch; "": robust's).
    # gm against cauchy on the six validation drives, offline median / p95 m: 202 0.28 / 0.79
    # -> 0.25 / 0.66, 203 0.28 / 0.55 -> 0.25 / 0.71, 212 0.18 / 0.44 -> 0.18 / 0.38, 213
    # 0.35 / 4.40 -> 0.30 / 0.82, 201 and 211 equal (README, sixth session)
    batch_robust: str = "gm"
    robust_k: float = 2.0  # sigmas (whitened units), kernel width
    gate_chi2: float = 16.27  # Mahalanobis^2 gate (chi2 3 dof, 99.9 %), against the prediction
    gate_max_sigma_m: float = 25.0  # m, no gate while the predicted position sigma is larger
    # fixes; after this many gated fixes in a row the estimate is taken as lost: fixes then
    # bypass the gate with a plain Gaussian (not robust) noise model until one passes the gate
    # again (a re-localization; 0 = never)
    gate_reset_after: int = 30
    # fixes whose quality score (the search's probability mass around its peak, in [0, 1])
    # is lower are rejected before the gate (0 = all kept)
    min_quality: float = 0.0
    # the first fix of a drive anchors the loop only when this many earlier frames' fixes,
    # carried by the odometry, agree with it (hypotheses.relocalize_radius_m / _yaw_deg);
    # until then fixes are held back as "unconfirmed" (0 = the first fix is used as it comes)
    confirm_first: int = 0

    @property
    def inflation(self) -> float:
        """The factor on the loop fixes' factor covariance in effect (1 when unset)."""
        return 1.0 if self.factor_inflation is None else float(self.factor_inflation)

    @property
    def online_inflation(self) -> float:
        """The factor on the online pass's fix factors in effect (:attr:`inflation` when
        ``online_factor_inflation`` is unset)."""
        v = self.online_factor_inflation
        return self.inflation if v is None else float(v)

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        check_range("min_quality", self.min_quality, ge=0, le=1)
        check_range("confirm_first", self.confirm_first, ge=0, le=1000)
        check_range("cov_scale", self.cov_scale, gt=0)
        if self.factor_inflation is not None:
            check_range("factor_inflation", self.factor_inflation, ge=1, le=1000)
        if self.online_factor_inflation is not None:
            check_range("online_factor_inflation", self.online_factor_inflation, ge=1, le=1000)
        check_range("min_sigma_m", self.min_sigma_m, gt=0)
        check_range("min_sigma_yaw_deg", self.min_sigma_yaw_deg, gt=0)
        check_range("max_sigma_m", self.max_sigma_m, gt=0)
        check_range("gate_reset_after", self.gate_reset_after, ge=0)
        check_range("robust_k", self.robust_k, gt=0)
        check_range("gate_chi2", self.gate_chi2, gt=0)
        check_range("gate_max_sigma_m", self.gate_max_sigma_m, gt=0)
        # batch_robust "" is robust's kernel
        for key, value in (("robust", self.robust), ("batch_robust", self.batch_robust or "none")):
            if value not in ROBUST_KERNELS:
                from sibcl_fg.config import ConfigError

                raise ConfigError(
                    f"{key}: expected one of {', '.join(ROBUST_KERNELS)}, got {value!r}"
                )


@dataclass
class HypothesisConfig:
    """Alternative fixes (the search's other strong modes) and re-localization by consensus."""

    # batch: rounds of re-choosing each frame's fix among its alternatives (the one nearest the
    # current estimate, a max-mixture solved by alternation; 0 = the first fix only)
    max_rounds: int = 3
    # online, once lost (fix.gate_reset_after gated fixes in a row): a fix re-localizes only
    # when this many of the gated fixes of the last relocalize_window frames, carried forward
    # by the odometry, agree with it (within relocalize_radius_m / relocalize_yaw_deg)
    relocalize_min_support: int = 3
    relocalize_window: int = 50  # frames
    relocalize_radius_m: float = 2.0  # m
    relocalize_yaw_deg: float = 10.0  # deg
    # online: a frame's candidate (its first fix or an alternative) is the one with the
    # largest logit_weight * (search logit) - Mahalanobis^2 / 2 to the prediction: a
    # max-mixture whose weights are the search's own (1: its softmax, as trained); 0: the one
    # nearest the prediction, whatever the search thought of it (per search logit)
    logit_weight: float = 0.0

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        check_range("max_rounds", self.max_rounds, ge=0)
        check_range("logit_weight", self.logit_weight, ge=0, le=100)
        check_range("relocalize_min_support", self.relocalize_min_support, ge=0)
        check_range("relocalize_window", self.relocalize_window, ge=1)
        check_range("relocalize_radius_m", self.relocalize_radius_m, gt=0)
        check_range("relocalize_yaw_deg", self.relocalize_yaw_deg, gt=0)


@dataclass
class FallbackConfig:
    """Never worse than odometry: the batch result drops every fix of a drive when too few of
    them agree with the smoothed trajectory, and says so."""

    enabled: bool = True
    min_inliers: int = 3  # fixes agreeing with the result
    min_inlier_fraction: float = 0.2  # of the fixes given to the batch
    inlier_chi2: float = 16.27  # Mahalanobis^2 of fix - smoothed pose under the fix covariance
    # with anchor fixes (independent of the loop): the loop's result is kept while it agrees
    # with at least this share of the anchors that the anchors' own solution agrees with
    referee_keep_share: float = 0.7
    # solve once more with only the fixes (and anchors) that agree with the result: many
    # outliers that agree with each other (a loop locked onto a wrong place for a while) each
    # still pull a little through the Cauchy kernel, and through the odometry they add up
    refit_inliers: bool = True

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        check_range("min_inliers", self.min_inliers, ge=0)
        check_range("min_inlier_fraction", self.min_inlier_fraction, ge=0, le=1)
        check_range("inlier_chi2", self.inlier_chi2, gt=0)
        check_range("referee_keep_share", self.referee_keep_share, ge=0, le=1)


@dataclass
class MapBiasConfig:
    """An offset between the satellite map and the world, estimated by the batch smoother: one
    2-D offset per frame, a slow random walk along the drive that may jump where the fixes
    jump against the odometry, so that a locally misregistered region of the map is absorbed
    as a jump in and a jump out instead of dragging the trajectory. On by default: where no
    closed region is found the batch is the plain one (the six validation drives: the same
    result to the millimetre)."""

    enabled: bool = True
    # m, each stretch between jumps is held at zero offset by a Cauchy prior of this sigma
    # (on its middle frame): firm where the map is right, nearly free in a shifted region
    prior_sigma_m: float = 0.1
    walk_sigma_m_per_sqrt_m: float = 0.003  # m per sqrt(m) travelled, the slow part
    # jumps looked for in (fix - dead reckoning): medians of jump_window frames either side
    # that differ by more than jump_min_m (less a drift's slope) let the walk step by
    # jump_sigma_m there
    jump_window: int = 20  # frames
    jump_min_m: float = 1.0  # m
    jump_sigma_m: float = 3.0  # m, the sigma of the walk's step at a jump
    # a step must also exceed this many sigmas of its own noise (from the fixes' scatter):
    # fixes of metres' noise find no region in chance steps
    jump_z: float = 5.0
    # m, a run of jumps is a region of the map (kept) when its steps sum to within this of
    # zero: the map shifts back on leaving it; a step nothing takes back is the odometry's
    # or a fix's changing mode, and is not given to the map
    jump_close_m: float = 0.5
    jump_close_per_m: float = 0.005  # m per m driven between the jumps: dead reckoning's drift
    jump_close_max_m: float = 1.5  # m, the closure's tolerance at most
    region_max_m: float = 500.0  # m driven, the longest region (a misregistration is local)
    # m, a misregistered map is off by a few metres: a longer step is a repeated block the
    # search aliased (the hypotheses choose there), never given to the map
    jump_max_m: float = 5.0

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        check_range("prior_sigma_m", self.prior_sigma_m, gt=0)
        check_range("walk_sigma_m_per_sqrt_m", self.walk_sigma_m_per_sqrt_m, gt=0)
        check_range("jump_window", self.jump_window, ge=2)
        check_range("jump_min_m", self.jump_min_m, gt=0)
        check_range("jump_sigma_m", self.jump_sigma_m, gt=0)
        check_range("jump_close_m", self.jump_close_m, gt=0)
        check_range("jump_z", self.jump_z, ge=0)
        check_range("jump_close_per_m", self.jump_close_per_m, ge=0, le=0.1)
        check_range("jump_close_max_m", self.jump_close_max_m, ge=self.jump_close_m)
        check_range("region_max_m", self.region_max_m, gt=0)
        check_range("jump_max_m", self.jump_max_m, gt=self.jump_min_m)


@dataclass
class FusionConfig:
    """The fusion back end: odometry noise, fix handling and iSAM2 settings."""

    odom: OdomNoiseConfig = field(default_factory=OdomNoiseConfig)
    fix: FixConfig = field(default_factory=FixConfig)
    hypotheses: HypothesisConfig = field(default_factory=HypothesisConfig)
    fallback: FallbackConfig = field(default_factory=FallbackConfig)
    map_bias: MapBiasConfig = field(default_factory=MapBiasConfig)
    isam_relinearize_threshold: float = 0.01  # tangent units (m, rad), iSAM2 relinearisation
    isam_relinearize_skip: int = 1  # updates between relinearisation checks

    def __post_init__(self) -> None:
        from sibcl_fg.config import check_range

        check_range("isam_relinearize_threshold", self.isam_relinearize_threshold, ge=0)
        check_range("isam_relinearize_skip", self.isam_relinearize_skip, ge=1)

"""The SIBCL single-frame localizer (paper Sec. III): GaFE + LM refinement (RPRB) + PAB.

``SIBCLModel.forward(batch)``:

1. GaFE on the ground image and on the satellite crop (one network for both views when
   ``shared_weights``, the paper's choice; two otherwise): per level ``(features, attention)``.
   A satellite crop whose side is not a multiple of the coarsest stride is first padded (right
   and bottom, replicate) to one, so that the solver's crop-to-level mapping is exact; the
   padded side is ``pred["sat_size_px"]``.
2. Points: the sample's LiDAR points (``points == "lidar"``) or, for the flat-ground ablation
   (HighlyAccurate's assumption), points back-projected from ground pixels below the horizon
   onto a plane :data:`FLAT_GROUND_HEIGHT_M` below the camera (:func:`flat_ground_points`),
   which replace ``points_cam`` and ``points_mask``.
3. The points are projected into the ground image (``Camera.project``); ground features and
   attention are sampled there, per level, bilinearly (``grid_sample`` with
   ``align_corners=True`` on ``uv_l = (uv + 0.5) / s - 0.5``, pixel (0, 0) centred at
   uv (0, 0)). They are fixed across the LM iterations.
4. ``LMSolver`` (``sibcl_fg.solver.lm``) refines ``pose_init`` coarse to fine.

``SIBCLModel.loss(batch, pred)``: L = L_RPRB(P_pre) + beta * L_PAB (``losses.py``), L_RPRB
averaged over the poses at the end of each level, L_PAB on the finest level over the points
valid at both P_init and P_gt, beta from L_RPRB(P_init); the batch mean is returned.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sibcl_fg.config import ConfigError, check_range
from sibcl_fg.data.sample import Sample
from sibcl_fg.geometry.camera import Camera
from sibcl_fg.solver.lm import LevelInput, LMSolver, SolverConfig
from sibcl_fg.solver.search import SearchConfig, SearchResult, pose_search, truth_nll

from .gafe import GaFE, check_levels, sample_image_points
from .losses import (
    RPRB_ROBUST_PX,
    pab_beta,
    pab_loss,
    point_contrast_loss,
    point_costs,
    reprojection_loss,
)

FLAT_GROUND_HEIGHT_M = 1.65
"""m: camera height above the ground plane of the flat-ground ablation (HighlyAccurate)."""
FLAT_GROUND_MAX_DEPTH_M = 40.0
"""m: farthest camera depth of a flat-ground point (rows closer to the horizon are skipped)."""
FLAT_GROUND_SEED = 0
"""Seed of the flat-ground pixel draw: the same pixels every batch (deterministic)."""

ENCODERS = ("light", "vgg16", "vgg19")
POINT_SOURCES = ("lidar", "flat_ground")
MODES = ("search", "lm")
"""``search``: exhaustive search on level ``search_level``, then LM on the finer levels;
``lm``: the paper's LM from the prior over all levels."""
NORM_STATS = ("running", "batch")
"""BatchNorm outside training (``ModelConfig.norm_stats``)."""
COV_LOG_FACTOR_MAX = 12.0
"""Bound of the exponent of ``ModelConfig.cov_coef``'s factor (e^12 ~ 1.6e5)."""


@dataclass
class ModelConfig:
    """The SIBCL model (GaFE, points, solver and loss)."""

    encoder: str = "light"  # "vgg16" | "vgg19" (torchvision state-dict layout) | "light"
    pretrained: str | None = None  # path to a local torchvision VGG state dict (.pth)
    strides: tuple[int, ...] = (16, 4, 1)  # px, output levels coarse to fine
    channels: tuple[int, ...] = (128, 128, 32)
    shared_weights: bool = True  # one GaFE for both views (paper); False = ablation
    points: str = "lidar"  # "lidar" | "flat_ground" (plane 1.65 m below the camera)
    solver: SolverConfig = field(default_factory=SolverConfig)
    mode: str = "search"  # "search" (global search, then LM) | "lm" (paper: LM from the prior)
    search: SearchConfig = field(default_factory=SearchConfig)
    search_level: int = 0  # pyramid level of the search (0 = coarsest); LM on the finer ones
    search_weight: float = 1.0  # weight of the search's NLL in the training loss
    min_quality: float = 0.0  # a fix whose quality is lower is `failed`
    # quality = sigmoid(q0 + q1 logit(search peak mass) + q2 cost per point) (fitted on the
    # validation towns by scripts/fit_quality.py; the default is the peak mass itself)
    quality_coef: tuple[float, float, float] = (0.0, 1.0, 0.0)
    # the fix covariance is the LM's (inverse Hessian) times exp(c0 + c1 logit(search peak
    # mass) + c2 cost per point): the Hessian alone does not rank good and bad fixes (held-out
    # AUC 0.49), the same two features do (fitted on the validation towns by
    # scripts/fit_fix_cov.py; the default leaves the LM's covariance as it is)
    cov_coef: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pab: bool = True  # the pose-aware branch loss
    pab_alpha: float = 10.0
    beta_low: float = 10.0  # px, mean reprojection distance at the prior: below -> beta = 0
    beta_high: float = 50.0  # cap of beta
    loss_clamp: float = 50.0  # px, clamp of the robust reprojection distance
    # weight of the point-feature InfoNCE at the true pose (every level; 0 = off): trains the
    # features from the truth without the solver (losses.point_contrast_loss)
    contrast_weight: float = 0.0
    contrast_points: int = 256  # points per frame in the InfoNCE
    contrast_tau: float = 0.1  # temperature of the cosine similarities
    contrast_min_sep_px: float = 1.0  # level px: nearer negatives are left out
    # BatchNorm outside training: "running" (torch's default: the running averages of the
    # training batches, one set for both views although a satellite image's activations have
    # a fraction of a ground image's variance) | "batch" (each forward's own statistics, as
    # the training normalises each view; the running averages are left as they are)
    norm_stats: str = "running"

    def __post_init__(self) -> None:
        if self.encoder not in ENCODERS:
            raise ConfigError(f"encoder: expected one of {list(ENCODERS)}, got {self.encoder!r}")
        if self.points not in POINT_SOURCES:
            raise ConfigError(f"points: expected one of {list(POINT_SOURCES)}, got {self.points!r}")
        if self.pretrained is not None and self.encoder == "light":
            raise ConfigError("pretrained: VGG weights need encoder vgg16 or vgg19, not 'light'")
        self.strides = tuple(int(s) for s in self.strides)
        self.channels = tuple(int(c) for c in self.channels)
        try:
            check_levels(self.strides, self.channels)
        except ValueError as err:
            raise ConfigError(f"strides/channels: {err}") from err
        if self.mode not in MODES:
            raise ConfigError(f"mode: expected one of {list(MODES)}, got {self.mode!r}")
        if not 0 <= int(self.search_level) < len(self.strides) - (self.mode == "search"):
            raise ConfigError(
                f"search_level: {self.search_level} leaves no finer level for the LM "
                f"(strides {list(self.strides)})"
            )
        if self.search_weight < 0 or not 0.0 <= self.min_quality <= 1.0:
            raise ConfigError(
                "search_weight must be >= 0 and min_quality in [0, 1], got "
                f"{self.search_weight} / {self.min_quality}"
            )
        check_range("pab_alpha", self.pab_alpha, ge=0)
        check_range("beta_low", self.beta_low, ge=0)  # px
        if not self.beta_low <= self.beta_high:
            raise ConfigError(f"beta_low ({self.beta_low}) must be <= beta_high ({self.beta_high})")
        check_range("loss_clamp", self.loss_clamp, gt=0)  # px
        check_range("contrast_weight", self.contrast_weight, ge=0)
        check_range("contrast_points", self.contrast_points, ge=2, le=100000)
        check_range("contrast_tau", self.contrast_tau, gt=0)
        for name in ("quality_coef", "cov_coef"):
            coef = tuple(float(c) for c in getattr(self, name))
            if len(coef) != 3 or not all(math.isfinite(c) for c in coef):
                raise ConfigError(f"{name}: expected 3 finite numbers, got {list(coef)}")
            setattr(self, name, coef)
        if self.norm_stats not in NORM_STATS:
            raise ConfigError(
                f"norm_stats: expected one of {list(NORM_STATS)}, got {self.norm_stats!r}"
            )
        check_range("contrast_min_sep_px", self.contrast_min_sep_px, ge=0)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (only those with ``requires_grad`` if asked)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def flat_ground_points(
    camera: Camera,
    n: int,
    height_m: float = FLAT_GROUND_HEIGHT_M,
    max_depth_m: float = FLAT_GROUND_MAX_DEPTH_M,
    seed: int = FLAT_GROUND_SEED,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` points a batch element on the plane ``y = height_m`` of the camera frame (y down).

    Pixels are drawn uniformly (a fixed ``seed``: the same pixels for the same image sizes)
    among the rows below the horizon whose ground depth ``z = height_m fy / (v - cy)`` is at
    most ``max_depth_m``, then back-projected. Returns ``points_cam`` ``(B, n, 3)`` and the
    mask ``(B, n)`` (all False when the image has no such row).
    """
    data = camera.data
    B = data.shape[0]
    w, h, _, fy, _, cy = data.unbind(-1)
    gen = torch.Generator().manual_seed(int(seed))
    r = torch.rand(B, n, 2, generator=gen, dtype=torch.float64).to(data.device, data.dtype)
    v_min = cy + height_m * fy / max_depth_m  # (B,)
    v_max = h - 0.5
    u = -0.5 + r[..., 0] * w[:, None]
    v = v_min[:, None] + r[..., 1] * (v_max - v_min).clamp(min=0.0)[:, None]
    depth = height_m * fy[:, None] / (v - cy[:, None]).clamp(min=1e-6)
    uv = torch.stack([u, v], -1)
    pts = camera.unproject(uv, depth)
    ok = (v_max > v_min)[:, None].expand(B, n)
    return pts, ok.clone()


def _sync(t: torch.Tensor) -> None:
    if t.is_cuda:
        torch.cuda.synchronize(t.device)


@dataclass
class PointSet:
    """The pose-independent half of a fix: a frame's points in its levelled IMU frame and the
    ground features and attention sampled at their image projections, per level.

    Several frames' sets, each moved into the newest frame by the odometry between them
    (:meth:`moved`) and joined (:meth:`cat`), give a multi-frame fix: the points of a longer
    stretch of road matched against one satellite crop by the same search and LM.
    """

    points_level: torch.Tensor  # (B, N, 3) m, levelled IMU frame (x forward, y left, z up)
    mask: torch.Tensor  # (B, N) bool, real points (not padding)
    f_grd: list[torch.Tensor]  # per level (B, N, C) ground features at the points
    a_grd: list[torch.Tensor]  # per level (B, N) ground attention at the points
    grd_valid: torch.Tensor  # (B, N) bool, the point projects into its image (and is real)

    def moved(self, delta: torch.Tensor) -> PointSet:
        """The set seen from another frame: ``delta`` (B, 3) = (dx_m, dy_m, dyaw_rad) is this
        frame's pose in that frame's levelled frame (x forward, y left), p' = R(dyaw) p + d."""
        c, s = torch.cos(delta[:, 2])[:, None], torch.sin(delta[:, 2])[:, None]
        x, y = self.points_level[..., 0], self.points_level[..., 1]
        xy = torch.stack([c * x - s * y + delta[:, None, 0], s * x + c * y + delta[:, None, 1]], -1)
        pts = torch.cat([xy.to(self.points_level.dtype), self.points_level[..., 2:]], -1)
        return dataclasses.replace(self, points_level=pts)

    @staticmethod
    def cat(sets: list[PointSet]) -> PointSet:
        """The union of several sets of the same batch size (concatenated along the points)."""

        def join(ts: list[torch.Tensor]) -> torch.Tensor:
            return torch.cat(ts, 1)

        return PointSet(
            join([s.points_level for s in sets]),
            join([s.mask for s in sets]),
            [join(list(f)) for f in zip(*[s.f_grd for s in sets], strict=True)],
            [join(list(a)) for a in zip(*[s.a_grd for s in sets], strict=True)],
            join([s.grd_valid for s in sets]),
        )


class SIBCLModel(nn.Module):
    """GaFE (shared or separate) + LMSolver; see the module docstring."""

    optional_state_keys = ("search_log_tau",)  # absent from checkpoints of older versions

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.gafe = GaFE.from_config(cfg)
        self.gafe_sat = None if cfg.shared_weights else GaFE.from_config(cfg)
        self.solver = LMSolver(cfg.solver, n_levels=len(cfg.strides))
        # log of the search softmax temperature (learned; unused in mode "lm")
        self.search_log_tau = nn.Parameter(torch.tensor(math.log(cfg.search.tau_init)))

    def train(self, mode: bool = True) -> SIBCLModel:
        """``nn.Module.train``; with ``cfg.norm_stats == "batch"`` the BatchNorm layers keep
        normalising with each forward's statistics outside training (momentum 0 there, so
        the running averages stay as the training left them)."""
        super().train(mode)
        if self.cfg.norm_stats == "batch":
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    if not hasattr(m, "train_momentum"):
                        m.train_momentum = m.momentum
                    m.train(True)
                    m.momentum = m.train_momentum if mode else 0.0
        return self

    # ------------------------------------------------------------------ helpers
    def count_parameters(self, trainable_only: bool = False) -> int:
        return count_parameters(self, trainable_only)

    def points(self, batch: Sample) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(points_cam, points_mask, points_level)`` the model uses for ``batch``."""
        if self.cfg.points == "flat_ground":
            n = batch.points_cam.shape[-2]
            pts, mask = flat_ground_points(batch.camera, n)
            batch = dataclasses.replace(batch, points_cam=pts, points_mask=mask)
        return batch.points_cam, batch.points_mask.bool(), batch.points_level()

    # ------------------------------------------------------------------ forward
    def satellite_features(self, sat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """GaFE levels ``[(features, attention), ...]`` of satellite images (B, 3, S, S)
        whose side is a multiple of the coarsest stride (a window the sequential localizer
        caches and slices crops from)."""
        if int(sat.shape[-1]) % max(self.cfg.strides) or int(sat.shape[-2]) % max(self.cfg.strides):
            raise ValueError(
                f"satellite window {tuple(sat.shape[-2:])} px: each side must be a multiple of "
                f"the coarsest stride {max(self.cfg.strides)}"
            )
        return (self.gafe_sat or self.gafe)(sat)

    def forward(
        self,
        batch: Sample,
        sat_levels: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        search_window_m: torch.Tensor | None = None,
        points: PointSet | None = None,
    ) -> dict[str, Any]:
        """Refine ``batch.pose_init``; ``sat_levels`` (optional) are precomputed satellite
        GaFE levels of exactly ``batch.satellite`` (e.g. sliced from a cached larger window),
        whose side must then be a multiple of the coarsest stride; ``search_window_m`` (B,)
        optional per-frame half windows of the search (m; e.g. 3 sigma of a fused prior);
        ``points`` (optional) the point set to match instead of the batch's own (a
        multi-frame fix: :class:`PointSet`; the ground image is then not read)."""
        image, sat = batch.image, batch.satellite
        t0 = time.perf_counter()
        # the solver maps crop pixels to level pixels as (uv + 0.5) * Ws / S - 0.5, exact for
        # GaFE (stride s: (uv + 0.5) / s - 0.5) only when S is a multiple of the coarsest
        # stride: pad the crop on the right and bottom (pixel coordinates are unchanged)
        pad = (-int(sat.shape[-1])) % max(self.cfg.strides)
        if sat_levels is not None and pad:
            raise ValueError(
                f"precomputed satellite levels need a crop side that is a multiple of "
                f"{max(self.cfg.strides)} px, got {int(sat.shape[-1])}"
            )
        if pad:
            sat = F.pad(sat, (0, pad, 0, pad), mode="replicate")
        grd_levels = self.gafe(image) if points is None else []
        if sat_levels is None:
            sat_levels = (self.gafe_sat or self.gafe)(sat)
        if torch.is_autocast_enabled(image.device.type):  # bf16 features -> fp32 solver
            grd_levels = [(f.float(), a.float()) for f, a in grd_levels]
            sat_levels = [(f.float(), a.float()) for f, a in sat_levels]
            with torch.autocast(device_type=image.device.type, enabled=False):
                return self._match(batch, grd_levels, sat_levels, sat, t0, search_window_m,
                                   points)  # fmt: skip
        return self._match(batch, grd_levels, sat_levels, sat, t0, search_window_m, points)

    def point_set(
        self, batch: Sample, grd_levels: list[tuple[torch.Tensor, torch.Tensor]] | None = None
    ) -> PointSet:
        """The frame's :class:`PointSet`: its points and the ground features at them (GaFE of
        ``batch.image`` unless its levels ``grd_levels`` are given)."""
        if grd_levels is None:
            grd_levels = self.gafe(batch.image)
        points_cam, mask, points_level = self.points(batch)
        uv, in_image = batch.camera.project(points_cam)
        f_grd, a_grd = [], []
        for (f_g, a_g), s in zip(grd_levels, self.cfg.strides, strict=True):
            f_grd.append(sample_image_points(f_g.float(), uv, s))
            a_grd.append(sample_image_points(a_g.float(), uv, s)[..., 0])
        return PointSet(points_level, mask, f_grd, a_grd, in_image & mask)

    def _match(
        self,
        batch: Sample,
        grd_levels: list[tuple[torch.Tensor, torch.Tensor]],
        sat_levels: list[tuple[torch.Tensor, torch.Tensor]],
        sat: torch.Tensor,
        t0: float,
        search_window_m: torch.Tensor | None,
        points: PointSet | None = None,
    ) -> dict[str, Any]:
        """Points, ground features at their projections, search and LM (see ``forward``);
        ``points``: a (multi-frame) point set to use instead of the batch's own."""
        _sync(sat_levels[-1][0])
        t1 = time.perf_counter()
        if points is None:
            points = self.point_set(batch, grd_levels)
        points_level, mask = points.points_level, points.mask
        levels = [
            LevelInput(F_sat=f_s, A_sat=a_s, f_grd=f, a_grd=a, grd_valid=points.grd_valid)
            for (f_s, a_s), f, a in zip(sat_levels, points.f_grd, points.a_grd, strict=True)
        ]

        S = int(sat.shape[-1])
        t2 = time.perf_counter()
        search, start, first = None, batch.pose_init.data, 0
        if self.cfg.mode == "search":
            search = self.search(levels, points_level, mask, batch, S, search_window_m)
            start, first = search.poses[:, 0].detach(), int(self.cfg.search_level) + 1
        t3 = time.perf_counter()
        res = self._refine(points_level, mask, batch, S, start, levels, first, search)
        _sync(res.pose)
        t4 = time.perf_counter()
        features = self.quality_features(search, res)
        quality = self.quality(features) if search is not None else torch.ones_like(res.pose[:, 0])
        failed = res.failed | (quality < self.cfg.min_quality)
        if search is not None:
            failed = failed | search.failed
        return {
            "pose": res.pose,
            "failed": failed,
            "covariance": res.covariance * self.cov_factor(features)[:, None, None],
            "quality": quality,
            **features,
            "cost": res.cost,
            "search": search,
            "pose_start": start,
            "iterates": res.iterates,
            "level_poses": res.level_poses,
            "solver": res,
            "features": {"sat": sat_levels, "grd": grd_levels},
            "levels": levels,
            "points_level": points_level,
            "points_mask": mask,
            "sat_size_px": S,
            "timing": {
                "gafe_ms": (t1 - t0) * 1e3,
                "search_ms": (t3 - t2) * 1e3,
                "lm_ms": (t4 - t3) * 1e3,
            },
        }

    def search(
        self,
        levels: list[LevelInput],
        points_level: torch.Tensor,
        mask: torch.Tensor,
        batch: Sample,
        sat_size_px: int,
        window_m: torch.Tensor | None = None,
    ) -> SearchResult:
        """The exhaustive search around ``batch.pose_init`` on level ``cfg.search_level``."""
        lv = levels[int(self.cfg.search_level)]
        return pose_search(lv.F_sat, lv.A_sat, lv.f_grd, lv.a_grd, lv.grd_valid, points_level,
                           mask, batch.pose_init.data, batch.sat_proj, sat_size_px,
                           self.cfg.search, self.search_log_tau.exp(), window_m)  # fmt: skip

    def _refine(
        self,
        points_level: torch.Tensor,
        mask: torch.Tensor,
        batch: Sample,
        S: int,
        start: torch.Tensor,
        levels: list[LevelInput],
        first: int,
        search: SearchResult | None,
    ) -> Any:
        """LM from ``start``; at test time with ``search.refine_top_k > 1`` from each of the
        top hypotheses, keeping the lowest final cost per element."""
        k = int(self.cfg.search.refine_top_k)
        if search is None or k <= 1 or self.training:
            return self.solver(points_level, mask, batch.sat_proj, S, start, levels, first)
        B = start.shape[0]
        starts = search.poses[:, :k].detach()
        k = starts.shape[1]
        valid = torch.isfinite(search.peak_logits[:, :k])
        starts = torch.where(valid[..., None], starts, start[:, None])

        def rep(t: torch.Tensor) -> torch.Tensor:
            return t.repeat_interleave(k, 0)

        lv_k = [LevelInput(*(rep(getattr(lv, f.name)) for f in dataclasses.fields(lv)))
                for lv in levels]  # fmt: skip
        proj = type(batch.sat_proj)(rep(batch.sat_proj.data))
        res = self.solver(rep(points_level), rep(mask), proj, S, starts.reshape(B * k, 3),
                          lv_k, first)  # fmt: skip
        cost = torch.where(res.failed | ~valid.reshape(-1), torch.full_like(res.cost, math.inf),
                           res.cost).reshape(B, k)  # fmt: skip
        best = cost.argmin(-1)
        pick = torch.arange(B, device=best.device) * k + best
        res.pose, res.failed = res.pose[pick], res.failed[pick]
        res.covariance, res.cost = res.covariance[pick], res.cost[pick]
        res.n_valid = res.n_valid[pick] if res.n_valid is not None else None
        res.level_poses = [p[pick] for p in res.level_poses]
        res.iterates = [p[pick] for p in res.iterates]
        return res

    @staticmethod
    def quality_features(search: SearchResult | None, res: Any) -> dict[str, torch.Tensor]:
        """(B,) each: the search's probability mass around its best peak (NaN without a
        search) and the final LM cost per valid point."""
        n = res.n_valid if res.n_valid is not None else torch.ones_like(res.cost)
        cost_mean = res.cost / n.to(res.cost.dtype).clamp(min=1)
        if search is None:
            mass = torch.full_like(res.pose[:, 0], math.nan)
        else:
            mass = search.peak_mass.to(res.pose.dtype)
        return {"peak_mass": mass, "cost_mean": cost_mean.to(res.pose.dtype)}

    @staticmethod
    def _score_terms(f: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) each: logit of the clamped peak mass (NaN without a search) and the cost per
        point with non-finite values made finite, the terms of :meth:`quality` and
        :meth:`cov_factor` (``eval.confidence.score_features`` is their numpy twin)."""
        logit_mass = torch.logit(f["peak_mass"].clamp(1e-6, 1 - 1e-6))
        cost = torch.nan_to_num(f["cost_mean"], nan=0.0, posinf=1e3, neginf=0.0)
        return logit_mass, cost

    def quality(self, f: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B,) in [0, 1]: ``sigmoid(q0 + q1 logit(peak mass) + q2 cost per point)`` of
        :meth:`quality_features` with ``cfg.quality_coef`` (the peak mass itself by default).
        The paper's mode has no search, hence no such score: ``forward`` gives 1 there."""
        q0, q1, q2 = (float(c) for c in self.cfg.quality_coef)
        logit_mass, cost = self._score_terms(f)
        return torch.sigmoid(q0 + q1 * logit_mass + q2 * cost)

    def cov_factor(self, f: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B,) the factor ``exp(c0 + c1 logit(peak mass) + c2 cost per point)`` of
        ``cfg.cov_coef`` that scales the LM's covariance (the peak-mass term drops out without a
        search; the exponent is clamped to +-COV_LOG_FACTOR_MAX)."""
        c0, c1, c2 = (float(c) for c in self.cfg.cov_coef)
        if c0 == c1 == c2 == 0.0:
            return torch.ones_like(f["cost_mean"])
        logit_mass, cost = self._score_terms(f)
        mass_term = torch.nan_to_num(c1 * logit_mass, nan=0.0)
        h = (c0 + mass_term + c2 * cost).clamp(-COV_LOG_FACTOR_MAX, COV_LOG_FACTOR_MAX)
        return torch.exp(h)

    @torch.no_grad()
    def predict(
        self,
        batch: Sample,
        sat_levels: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        search_window_m: torch.Tensor | None = None,
        points: PointSet | None = None,
    ) -> dict[str, Any]:
        """``forward`` without autograd (the train/eval mode is left as it is)."""
        return self.forward(batch, sat_levels, search_window_m, points)

    # ------------------------------------------------------------------ loss
    def loss(self, batch: Sample, pred: dict[str, Any]) -> dict[str, torch.Tensor]:
        """``{"total", "rprb", "search_nll", "pab", "contrast", "beta", "rprb_init"}``: batch
        means (``total`` differentiable); elements whose loss is not finite are left out of
        ``total``."""
        cfg = self.cfg
        pts, mask = pred["points_level"], pred["points_mask"]
        proj = batch.sat_proj
        gt = batch.pose_gt.data.to(pts.dtype)
        init = batch.pose_init.data.to(pts.dtype)

        def rprb(pose: torch.Tensor) -> torch.Tensor:
            return reprojection_loss(pts, proj, pose, gt, RPRB_ROBUST_PX, cfg.loss_clamp, mask)

        level_poses = pred["level_poses"] or [pred["pose"]]
        l_rprb = torch.stack([rprb(p) for p in level_poses]).mean(0)
        search = pred.get("search")
        if search is not None:
            l_search, _ = truth_nll(search, init.to(torch.float64), gt.to(torch.float64))
            l_search = l_search.to(l_rprb.dtype)
        else:
            l_search = torch.zeros_like(l_rprb)
        l_init = rprb(init).detach()
        beta = pab_beta(l_init, cfg.beta_low, cfg.beta_high)
        if cfg.pab:
            level = pred["levels"][-1]
            S = int(pred.get("sat_size_px", batch.satellite.shape[-1]))
            args = (proj, S, cfg.solver.robust, cfg.solver.robust_scale)
            c_init, v_init = point_costs(level, pts, init, *args)
            c_gt, v_gt = point_costs(level, pts, gt, *args)
            common = v_init & v_gt & mask
            zero = torch.zeros_like(c_init)
            dis_init = torch.where(common, c_init, zero).sum(-1)
            dis_gt = torch.where(common, c_gt, zero).sum(-1)
            l_pab = pab_loss(dis_init, dis_gt, cfg.pab_alpha)
            l_pab = torch.where(common.any(-1), l_pab, torch.zeros_like(l_pab))
        else:
            l_pab = torch.zeros_like(l_rprb)
        if cfg.contrast_weight > 0:
            S = int(pred.get("sat_size_px", batch.satellite.shape[-1]))
            l_contrast = torch.stack([
                point_contrast_loss(level, pts, gt, proj, S, mask, n_points=cfg.contrast_points,
                                    tau=cfg.contrast_tau, min_sep_px=cfg.contrast_min_sep_px)
                for level in pred["levels"]
            ]).mean(0).to(l_rprb.dtype)  # fmt: skip
        else:
            l_contrast = torch.zeros_like(l_rprb)
        per = l_rprb + beta * l_pab + cfg.search_weight * l_search
        per = per + cfg.contrast_weight * l_contrast
        ok = torch.isfinite(per)
        total = torch.where(ok, per, torch.zeros_like(per)).sum() / ok.sum().clamp(min=1)
        return {
            "total": total,
            "rprb": l_rprb.detach().mean(),
            "search_nll": l_search.detach().mean(),
            "pab": l_pab.detach().mean(),
            "contrast": l_contrast.detach().mean(),
            "beta": beta.mean(),
            "rprb_init": l_init.mean(),
        }


__all__ = [
    "FLAT_GROUND_HEIGHT_M",
    "ModelConfig",
    "SIBCLModel",
    "count_parameters",
    "flat_ground_points",
]

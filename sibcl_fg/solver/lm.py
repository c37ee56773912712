"""Batched Levenberg-Marquardt pose refinement: the paper's RPRB (SIBCL, ICRA 2023, eqs. 5-8).

For every level (coarse to fine, each started from the previous level's result) and every
iteration the solver

* projects the levelled LiDAR points with the current 3-DoF pose ``P = (east, north, yaw)``
  into the satellite feature map (``sibcl_fg.geometry.satellite`` conventions, then
  ``uv_l = (uv + 0.5) Ws / S - 0.5`` from crop pixels to feature pixels),
* forms the residuals ``r_i = F_sat[uv_i(P)] - f_grd_i`` (eq. 5, bilinear lookup) and weights
  ``w_i = A_sat[uv_i(P)] a_grd_i`` (eq. 6) times the robust cost's ``rho'(||r_i||^2)`` (eq. 7),
* builds ``H = J^T W J`` and ``g = J^T W r`` with the analytic Jacobian
  ``J_i = dF/duv . duv/dxy . dxy/dP`` (eq. 7; ``dF/duv`` is the exact derivative of the bilinear
  interpolation of the 4 gathered neighbours),
* and steps ``delta = -(H + lambda diag(H))^-1 g`` (eq. 8) through a Cholesky factorisation
  (``torch.linalg.cholesky_ex``; more damping, then a pseudo-inverse, if it fails; it never
  raises). ``lambda = 10 ** (-6 + 11 sigmoid(c))`` with ``c`` learned per level (starts at 0,
  as the public code) or fixed.

The update is additive in (east, north, yaw): metres and radians in the sample's local ENU
frame; yaw is not wrapped. Points outside the feature map at the current pose (their four
bilinear neighbours not all inside), not ``grd_valid`` / ``points_mask``, or with non-finite
coordinates get exactly zero weight. A batch element ``failed`` when a level has fewer than
``min_points`` valid points or a non-finite value (pose, projection, ground features or
attention of a usable point, the system or the step); its pose is then the input of the
failing level and it is not touched any more; nothing raises. At test time (module in eval
mode and ``cfg.early_stop``) an element stops its level once ``|delta_xy| < stop_trans_m`` and
``|delta_yaw| < stop_rot_rad``; the batch keeps running with it masked, and a level ends when
all elements stopped. The covariance is the inverse of the Gauss-Newton Hessian ``J^T W J``
at the final pose on the finest level (no damping), in m^2, m rad, rad^2: a covariance for
unit feature noise, for the fusion to calibrate.

The level's system is computed by :class:`~sibcl_fg.solver.level_system.LevelSystem` (the fast
path); :mod:`sibcl_fg.solver.residuals` is its plain formulation. Their names are importable
from here too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from sibcl_fg.config import check_range
from sibcl_fg.geometry.satellite import SatelliteProjection

from .level_system import LevelEval, LevelSystem
from .residuals import (
    FactoredJacobian,
    LevelInput,
    _to_level,  # noqa: F401 - the tests reach the feature-pixel scaling here
    bilinear_sample,
    build_system,
    level_scale,
    residuals,
)
from .robust import get_robust_cost

# --------------------------------------------------------------------------------------------
# Configuration and results
# --------------------------------------------------------------------------------------------


MAX_ITERATIONS = 1000
"""The most LM iterations a level (``solver.iterations``; the paper uses 20)."""


@dataclass
class SolverConfig:
    iterations: int = 20  # per level (paper: 20; the public code trains with 15)
    robust: str = "barron"  # barron | cauchy | huber
    robust_scale: float = 0.1  # unitless (feature distance)
    learn_damping: bool = True  # lambda = 10 ** (-6 + 11 * sigmoid(c)), c per level, starts at 0
    fixed_lambda: float = 1e-3  # used when learn_damping is False
    early_stop: bool = True  # at test time only (model.eval()): stop a level on a small update
    stop_trans_m: float = 0.01  # m  (paper: update below 0.01)
    stop_rot_rad: float = 0.00017  # rad (0.01 deg)
    min_points: int = 10  # fewer valid points -> failed
    max_step_m: float = 5.0  # m, clamp of one update's translation (robustness)

    def __post_init__(self) -> None:
        # the keys carry the section name; from_dict completes them (model.solver.iterations)
        check_range("solver.iterations", self.iterations, ge=1)
        check_range("solver.iterations", self.iterations, le=MAX_ITERATIONS)
        check_range("solver.robust_scale", self.robust_scale, gt=0)
        check_range("solver.fixed_lambda", self.fixed_lambda, ge=0)
        check_range("solver.stop_trans_m", self.stop_trans_m, ge=0)  # 0: never stops early
        check_range("solver.stop_rot_rad", self.stop_rot_rad, ge=0)
        check_range("solver.min_points", self.min_points, ge=1)
        check_range("solver.max_step_m", self.max_step_m, gt=0)


@dataclass
class SolverResult:
    pose: Tensor  # (B, 3) east, north, yaw (rad)
    failed: Tensor  # (B,) bool
    covariance: Tensor  # (B, 3, 3) inverse final Hessian (m^2, m rad, rad^2); inf diag if failed
    iterates: list[Tensor] = field(default_factory=list)  # (B, 3) after every iteration
    level_poses: list[Tensor] = field(default_factory=list)  # (B, 3) at the end of each level
    cost: Tensor | None = None  # (B,) final weighted robust cost sum_i w_i rho(||r_i||^2)
    iterations: list[int] = field(default_factory=list)  # iterations run per level (diagnostic)
    n_valid: Tensor | None = None  # (B,) points valid at the final pose on the finest level


# --------------------------------------------------------------------------------------------
# The damped step and the covariance
# --------------------------------------------------------------------------------------------


def lm_step(H: Tensor, g: Tensor, lam: Tensor | float, eps: float = 1e-9) -> tuple[Tensor, Tensor]:
    """``delta = -(H + lam diag(H))^-1 g`` (eq. 8) for a batch; never raises.

    ``lam`` is a float, a 0-d or a (B,) tensor. Each damping term ``lam H_jj`` is at least
    ``eps`` (PixLoc clamps it likewise), so an all-zero ``H`` gives a zero step. Cholesky
    (``torch.linalg.cholesky_ex``); elements whose factorisation fails are retried with 10x
    the damping plus a ridge, then solved with a pseudo-inverse. Returns ``delta`` (B, 3) and
    ``ok`` (B,): False where ``H``, ``g`` or the step are not finite (the step is then 0).
    """
    lam_t = torch.as_tensor(lam, dtype=H.dtype, device=H.device)
    if lam_t.ndim == 1:
        lam_t = lam_t[:, None]
    delta, ok, _ = _lm_step(H, g, lam_t, eps)
    return delta, ok


def _lm_step(H: Tensor, g: Tensor, lam_t: Tensor, eps: float) -> tuple[Tensor, Tensor, bool]:
    """``lm_step`` for a ready damping tensor; also says whether every element is ok."""
    diag = H.diagonal(dim1=-2, dim2=-1)
    A = H + torch.diag_embed((diag * lam_t).clamp(min=eps))
    L, info = torch.linalg.cholesky_ex(A)  # a nan / inf pivot also gives info > 0
    if bool(info.any()):
        delta, ok = _lm_step_fallback(H, g, lam_t, eps)
        return delta, ok, bool(ok.all())
    delta = -torch.cholesky_solve(g[..., None], L)[..., 0]
    # A non-finite off-diagonal of H or entry of g makes the factor or the step non-finite; a
    # non-finite diagonal is checked directly. One reduction (bounded features: no overflow).
    ok = torch.isfinite((delta + diag).sum(-1))
    all_ok = bool(ok.all())
    if not all_ok:
        delta = torch.where(ok[:, None], delta, torch.zeros_like(delta))
    return delta, ok, all_ok


def _lm_step_fallback(H: Tensor, g: Tensor, lam_t: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """``lm_step`` for a batch where some Cholesky factorisation failed: sanitise non-finite
    systems, retry with 10x damping plus a ridge, then a pseudo-inverse."""
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    finite = torch.isfinite(H).all(-1).all(-1) & torch.isfinite(g).all(-1)
    H = torch.where(finite[:, None, None], H, eye)
    g = torch.where(finite[:, None], g, torch.zeros_like(g))
    diag = H.diagonal(dim1=-2, dim2=-1)
    A = H + torch.diag_embed((diag * lam_t).clamp(min=eps))
    bad = torch.linalg.cholesky_ex(A.detach())[1] != 0
    ridge = diag.abs().amax(-1, keepdim=True) * 1e-6 + eps
    A2 = H + torch.diag_embed(diag.abs() * (10 * lam_t + 1) + ridge)
    A = torch.where(bad[:, None, None], A2, A)
    bad = torch.linalg.cholesky_ex(A.detach())[1] != 0
    # Cholesky where it works, a pseudo-inverse elsewhere (each on sanitised matrices)
    L = torch.linalg.cholesky_ex(torch.where(bad[:, None, None], eye, A))[0]
    delta = -torch.cholesky_solve(g[..., None], L)[..., 0]
    if bool(bad.any()):
        A_p = torch.where(bad[:, None, None], A, eye)
        delta_p = -(torch.linalg.pinv(A_p, hermitian=True) @ g[..., None])[..., 0]
        delta = torch.where(bad[:, None], delta_p, delta)
    ok = finite & torch.isfinite(delta).all(-1)
    delta = torch.where(ok[:, None], delta, torch.zeros_like(delta))
    return delta, ok


def damping_lambda(c: Tensor) -> Tensor:
    """The learned damping of the public code: ``10 ** (-6 + 11 sigmoid(c))``."""
    return torch.pow(10.0, -6.0 + 11.0 * torch.sigmoid(c))


def hessian_covariance(H: Tensor, failed: Tensor | None = None) -> Tensor:
    """Inverse of symmetric PSD ``H`` (B, 3, 3); inf-filled diagonal (0 elsewhere) where ``H`` is
    not finite or not positive definite, or ``failed``. Never NaN."""
    n = H.shape[-1]
    eye = torch.eye(n, dtype=H.dtype, device=H.device)
    Hs = 0.5 * (H + H.transpose(-1, -2))
    good = torch.isfinite(Hs).all(-1).all(-1)
    if failed is not None:
        good = good & ~failed
    Hs = torch.where(good[:, None, None], Hs, eye)
    L, info = torch.linalg.cholesky_ex(Hs)
    good = good & (info == 0)
    L = torch.where(good[:, None, None], L, eye)
    cov = torch.cholesky_inverse(L)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    good = good & torch.isfinite(cov).all(-1).all(-1)
    inf_diag = torch.diag_embed(torch.full((H.shape[0], n), math.inf, dtype=H.dtype))
    return torch.where(good[:, None, None], cov, inf_diag.to(H.device))


# --------------------------------------------------------------------------------------------
# The solver module
# --------------------------------------------------------------------------------------------


class LMSolver(nn.Module):
    """Coarse-to-fine batched LM over (east, north, yaw); holds the learned damping per level.

    ``damping`` (n_levels,) is the parameter ``c`` of ``lambda = 10 ** (-6 + 11 sigmoid(c))``
    (a frozen parameter when ``cfg.learn_damping`` is False; ``fixed_lambda`` is used then).
    ``num_threads`` (attribute, default None = the caller's ``torch.set_num_threads``) runs the
    forward with that many threads and restores the setting afterwards.
    """

    def __init__(self, cfg: SolverConfig | None = None, n_levels: int = 3) -> None:
        super().__init__()
        self.cfg = cfg or SolverConfig()
        if self.cfg.robust not in ("barron", "cauchy", "huber"):
            get_robust_cost(self.cfg.robust)  # raises a clear error
        self.n_levels = int(n_levels)
        self.damping = nn.Parameter(
            torch.zeros(self.n_levels), requires_grad=self.cfg.learn_damping
        )
        self._workspace: dict = {}  # scratch memory reused across calls (not state)
        # torch threads for ``forward`` (None: the caller's setting). The solver runs many
        # small ops; on a shared machine whose other core is busy, 1 avoids OpenMP stalls.
        self.num_threads: int | None = None

    def lambdas(self) -> Tensor:
        """(n_levels,) damping factors."""
        if self.cfg.learn_damping:
            return damping_lambda(self.damping)
        return torch.full_like(self.damping, self.cfg.fixed_lambda).detach()

    @property
    def early_stopping(self) -> bool:
        return (not self.training) and self.cfg.early_stop

    def forward(
        self,
        points_level: Tensor,
        points_mask: Tensor,
        sat_proj: SatelliteProjection,
        sat_size_px: int,
        pose_init: Tensor,
        levels: list[LevelInput],
        first_level: int = 0,
    ) -> SolverResult:
        """Refine ``pose_init`` over ``levels[first_level:]`` (all levels must be given, so
        that each keeps its own damping; a coarse search may replace the first ones)."""
        args = (points_level, points_mask, sat_proj, sat_size_px, pose_init, levels, first_level)
        if self.num_threads is None or self.num_threads == torch.get_num_threads():
            return self._solve(*args)
        before = torch.get_num_threads()
        torch.set_num_threads(self.num_threads)
        try:
            return self._solve(*args)
        finally:
            torch.set_num_threads(before)

    def _solve(
        self,
        points_level: Tensor,
        points_mask: Tensor,
        sat_proj: SatelliteProjection,
        sat_size_px: int,
        pose_init: Tensor,
        levels: list[LevelInput],
        first_level: int = 0,
    ) -> SolverResult:
        cfg = self.cfg
        if len(levels) != self.n_levels:
            raise ValueError(f"expected {self.n_levels} levels, got {len(levels)}")
        if not 0 <= int(first_level) < self.n_levels:
            raise ValueError(f"first_level must be in [0, {self.n_levels}), got {first_level}")
        if pose_init.ndim != 2 or pose_init.shape[-1] != 3:
            raise ValueError(f"pose_init must be (B, 3), got {tuple(pose_init.shape)}")
        dt = pose_init.dtype
        points = points_level.to(dt)
        pts_ok = torch.isfinite(points).all(-1)
        mask = points_mask.bool() & pts_ok
        failed = ~torch.isfinite(pose_init).all(-1)
        pose = torch.where(failed[:, None], torch.zeros_like(pose_init), pose_init)
        lams = self.lambdas().to(dt)

        iterates: list[Tensor] = []
        level_poses: list[Tensor] = []
        n_iters: list[int] = []
        system: LevelSystem | None = None
        level_in = pose
        for li, level in enumerate(levels):
            if li < first_level:
                continue
            system = LevelSystem(
                level,
                points,
                mask,
                sat_proj,
                sat_size_px,
                cfg.robust,
                cfg.robust_scale,
                workspace=self._workspace,
            )
            failed = failed | system.bad_input
            level_in = pose
            pose, failed, it = self._refine_level(system, pose, failed, lams[li], iterates)
            n_iters.append(it)
            level_poses.append(pose)

        assert system is not None
        ev = system.evaluate(pose, need_cost=True)
        bad = ((ev.n_valid < cfg.min_points) | ~ev.finite) & ~failed
        if bool(bad.any()):
            pose = torch.where(bad[:, None], level_in, pose)
            failed = failed | bad
        cov = hessian_covariance(ev.H, failed)
        cost = torch.nan_to_num(ev.cost, nan=math.inf)
        return SolverResult(
            pose=pose,
            failed=failed,
            covariance=cov,
            iterates=iterates,
            level_poses=level_poses,
            cost=cost,
            iterations=n_iters,
            n_valid=ev.n_valid,
        )

    def _refine_level(
        self,
        system: LevelSystem,
        pose: Tensor,
        failed: Tensor,
        lam: Tensor,
        iterates: list[Tensor],
    ) -> tuple[Tensor, Tensor, int]:
        """The LM iterations of one level from ``pose`` (B, 3); every iterate is appended to
        ``iterates``. Returns the level's pose, the updated ``failed`` and the iterations run.
        An element that fails here gets the level's input pose back."""
        cfg = self.cfg
        dt = pose.dtype
        early = self.early_stopping
        thr_t, thr_r, max_t = cfg.stop_trans_m, cfg.stop_rot_rad, cfg.max_step_m
        level_in = pose
        active = ~failed
        active_f = active[:, None].to(dt)
        it = 0
        for it in range(1, cfg.iterations + 1):  # noqa: B007
            ev = system.evaluate(pose)
            delta, ok, all_ok = _lm_step(ev.H, ev.g, lam, 1e-9)
            few = ev.n_valid < cfg.min_points
            newly = None
            if not all_ok or bool(few.any()):
                bad = few | ~ok
                newly = bad & active
                failed = failed | newly
                active = active & ~bad
                active_f = active[:, None].to(dt)
            t_norm = delta[:, :2].norm(dim=-1)
            if max_t > 0 and bool((t_norm > max_t).any()):
                fac = max_t / t_norm.clamp(min=max_t)
                delta = delta * torch.stack([fac, fac, torch.ones_like(fac)], -1)
                t_norm = t_norm * fac
            pose = torch.addcmul(pose, delta, active_f)
            if newly is not None:
                pose = torch.where(newly[:, None], level_in, pose)
            iterates.append(pose)
            if early:
                small = (t_norm < thr_t) & (delta[:, 2].abs() < thr_r)
                active = active & ~small
                active_f = active[:, None].to(dt)
            if (early or newly is not None) and not bool(active.any()):
                break
        return pose, failed, it


__all__ = [
    "FactoredJacobian",
    "LMSolver",
    "LevelEval",
    "LevelInput",
    "LevelSystem",
    "SolverConfig",
    "SolverResult",
    "bilinear_sample",
    "build_system",
    "damping_lambda",
    "hessian_covariance",
    "level_scale",
    "lm_step",
    "residuals",
]

"""SIBCL's losses (paper Sec. III-C, III-D): L = L_RPRB(P_pre) + beta * L_PAB.

* :func:`reprojection_loss` (RPRB): per batch element, the mean over the valid points of the
  satellite-pixel distance between a point's projections at two poses,
  ``d_i = || uv_sat(P_a, p_i) - uv_sat(P_b, p_i) ||`` (the paper sums squares; the public code
  takes a robust mean), through the pseudo-Huber ``sqrt(d^2 + c^2) - c`` (``~d^2 / 2c`` near the
  optimum, ``~d`` far away) and clamped at 50 px. Distances, not squares: with +-10 m priors
  (~50 px) a squared loss would sit at the clamp, without gradient, for almost every frame; the
  beta thresholds 10 / 50 then read as pixel distances. ``c`` = :data:`RPRB_ROBUST_PX`.
* :func:`weighted_distance`: ``Dis(P) = sum_i w_i rho(||r_i||^2)`` (eq. 9) on one feature level,
  with ``r_i = F_sat[uv_sat(P, p_i)] - f_grd_i``, ``w_i = A_sat[uv_sat(P, p_i)] * a_grd_i`` and
  ``rho`` the solver's robust cost (``sibcl_fg.solver.robust.ROBUST_COSTS``).
* :func:`pab_loss` (PAB): the soft-margin triplet ``log(1 + exp(alpha (1 - Dis_init / Dis_gt)))``
  (eq. 8), computed as ``softplus``.
* :func:`pab_beta`: ``beta = 0`` if ``L_RPRB(P_init) < low``, ``L_RPRB(P_init)`` in
  ``[low, high]``, ``high`` above (eq. 11); a weight, never differentiated.

Satellite sampling follows the solver's contract: the feature map of level ``l`` covers the
whole ``S x S`` crop, a crop pixel ``uv`` maps to ``uv_l = (uv + 0.5) * (W_l / S) - 0.5``, sampled
bilinearly with ``align_corners=True`` (pixel centres at integers); a point is valid when ``uv``
lies in ``[0, S - 1]`` (all bilinear neighbours inside, ``SatelliteProjection.valid``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from sibcl_fg.geometry.satellite import SatelliteProjection, body_to_sat_uv

RPRB_ROBUST_PX = 2.0
"""px: scale ``c`` of the pseudo-Huber applied to the squared reprojection distance."""

RobustFn = Callable[[torch.Tensor, float], tuple[torch.Tensor, torch.Tensor]]


def robust_distance(d2: torch.Tensor, c: float | None) -> torch.Tensor:
    """Pseudo-Huber distance ``sqrt(d2 + c^2) - c`` of a squared distance (``d2 / 2c`` near 0,
    ``~sqrt(d2)`` far away); plain ``sqrt(d2)`` when ``c`` is None."""
    if c is None:
        return torch.sqrt(d2 + 1e-12)
    c = float(c)
    return torch.sqrt(d2 + c * c) - c


def _masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean(-1)
    m = mask.to(x.dtype)
    return (x * m).sum(-1) / m.sum(-1).clamp(min=1.0)


def reprojection_loss(
    points_level: torch.Tensor,
    proj: SatelliteProjection,
    pose_a: torch.Tensor,
    pose_b: torch.Tensor,
    robust: float | None = RPRB_ROBUST_PX,
    clamp: float | None = 50.0,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_RPRB between poses ``pose_a`` and ``pose_b`` ``(B, 3)`` (east, north, yaw rad), ``(B,)``.

    ``points_level`` ``(B, N, 3)`` in the levelled IMU frame, ``mask`` ``(B, N)`` the points to
    average over (``None``: all; an element without valid points gives 0). ``robust``: the
    pseudo-Huber scale in px (``None``: plain distance in px); ``clamp``: upper bound of the
    per-element loss (``None``: none). Differentiable in both poses.
    """
    uv_a = body_to_sat_uv(points_level, pose_a, proj)
    uv_b = body_to_sat_uv(points_level, pose_b, proj)
    d2 = ((uv_a - uv_b) ** 2).sum(-1)
    # In pixels of distance, not squared: with +-10 m priors (~50 px) a squared loss would sit
    # at the clamp (no gradient) for almost every frame; the clamp and beta's 10/50 thresholds
    # then read as pixel distances, as in PixLoc-style public code.
    loss = _masked_mean(robust_distance(d2, robust), mask)
    if clamp is not None:
        loss = loss.clamp(max=float(clamp))
    return loss


def pab_beta(l_rprb_init: torch.Tensor, low: float = 10.0, high: float = 50.0) -> torch.Tensor:
    """beta of eq. 11: 0 below ``low``, the value itself in ``[low, high]``, ``high`` above."""
    l = l_rprb_init.detach()
    return torch.where(l < low, torch.zeros_like(l), l.clamp(max=float(high)))


def pab_loss(dis_init: torch.Tensor, dis_gt: torch.Tensor, alpha: float = 10.0) -> torch.Tensor:
    """L_PAB = log(1 + exp(alpha (1 - Dis(P_init) / Dis(P_gt)))) (eq. 8), elementwise.

    ``Dis(P_gt)`` is floored at 1e-12 (a perfect match gives a large ratio, hence ~0 loss).
    """
    ratio = dis_init / dis_gt.clamp(min=1e-12)
    return F.softplus(alpha * (1.0 - ratio))


def _robust_fn(robust: str | RobustFn) -> RobustFn:
    if callable(robust):
        return robust
    from sibcl_fg.solver.robust import ROBUST_COSTS

    if robust not in ROBUST_COSTS:
        raise ValueError(f"unknown robust cost {robust!r}; expected one of {sorted(ROBUST_COSTS)}")
    return ROBUST_COSTS[robust]


def sample_satellite(
    feat: torch.Tensor, uv: torch.Tensor, sat_size_px: int | float
) -> torch.Tensor:
    """Bilinear samples ``(B, N, C)`` of a satellite map ``(B, C, H_l, W_l)`` at crop pixels
    ``uv`` ``(B, N, 2)`` (the solver's convention, see the module docstring)."""
    h_l, w_l = feat.shape[-2:]
    scale = uv.new_tensor([w_l / float(sat_size_px), h_l / float(sat_size_px)])
    uv_l = (uv + 0.5) * scale - 0.5
    den = uv.new_tensor([max(w_l - 1, 1), max(h_l - 1, 1)])
    grid = (2.0 * uv_l / den - 1.0).to(feat.dtype)[:, None]  # (B, 1, N, 2)
    out = F.grid_sample(feat, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].transpose(1, 2)


def point_costs(
    level: Any,
    points_level: torch.Tensor,
    pose: torch.Tensor,
    proj: SatelliteProjection,
    sat_size_px: int,
    robust: str | RobustFn = "barron",
    scale: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-point ``w_i rho(||r_i||^2)`` ``(B, N)`` at ``pose`` on one level and the validity
    ``(B, N)`` (inside the crop at ``pose`` and ``level.grd_valid``).

    ``level`` has the fields of ``sibcl_fg.solver.lm.LevelInput`` (F_sat, A_sat, f_grd, a_grd,
    grd_valid). Invalid points get cost 0.
    """
    uv = body_to_sat_uv(points_level, pose, proj)
    valid = proj.valid(uv) & level.grd_valid
    f_sat = sample_satellite(level.F_sat, uv, sat_size_px)
    a_sat = sample_satellite(level.A_sat, uv, sat_size_px)[..., 0]
    r2 = ((f_sat - level.f_grd) ** 2).sum(-1)
    rho, _ = _robust_fn(robust)(r2, scale)
    cost = a_sat * level.a_grd * rho
    return torch.where(valid, cost, torch.zeros_like(cost)), valid


def weighted_distance(
    level: Any,
    points_level: torch.Tensor,
    pose: torch.Tensor,
    proj: SatelliteProjection,
    sat_size_px: int,
    robust: str | RobustFn = "barron",
    scale: float = 0.1,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dis(P) = sum_i w_i rho(||r_i||^2) (eq. 9) over the points valid at ``pose`` (and in
    ``mask`` when given), ``(B,)``."""
    cost, valid = point_costs(level, points_level, pose, proj, sat_size_px, robust, scale)
    if mask is not None:
        cost = torch.where(mask & valid, cost, torch.zeros_like(cost))
    return cost.sum(-1)


def point_contrast_loss(
    level: Any,
    points_level: torch.Tensor,
    pose_gt: torch.Tensor,
    proj: SatelliteProjection,
    sat_size_px: int,
    mask: torch.Tensor,
    *,
    n_points: int = 256,
    tau: float = 0.1,
    min_sep_px: float = 1.0,
) -> torch.Tensor:
    """InfoNCE of the points' ground features against the satellite features at their true
    places, ``(B,)``: each point's ground feature should be closer (cosine, temperature
    ``tau``) to the satellite feature under it at ``pose_gt`` than to the satellite features
    under the frame's other points. No solver is involved: the features learn where a point
    belongs from the truth alone, as the cross-view classification losses train.

    Up to ``n_points`` points per frame take part (the first valid ones: the points are a random
    sample already); a negative closer than ``min_sep_px`` level pixels to the positive is left
    out (it shows nearly the same satellite pixel, not another place). A frame with fewer than
    two valid points gets 0."""
    uv = body_to_sat_uv(points_level, pose_gt, proj)
    valid = proj.valid(uv) & level.grd_valid & mask
    n = min(int(n_points), int(valid.shape[-1]))
    # the first n valid points of each frame (stable: index order among the valid)
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[..., :n]
    uv_k = torch.gather(uv, 1, order[..., None].expand(-1, -1, 2))
    ok = torch.gather(valid, 1, order)
    f_grd = torch.gather(level.f_grd, 1, order[..., None].expand(-1, -1, level.f_grd.shape[-1]))
    f_sat = sample_satellite(level.F_sat, uv_k, sat_size_px)
    logits = torch.einsum("bic,bjc->bij", f_grd, f_sat) / tau
    px = float(sat_size_px) / float(level.F_sat.shape[-1])  # crop px per level px
    near = torch.cdist(uv_k, uv_k) < min_sep_px * px
    eye = torch.eye(n, dtype=torch.bool, device=uv.device)
    drop = (near & ~eye) | ~ok[:, None, :]
    # a large finite value, not -inf: a row with no valid point stays finite in its backward
    logits = logits.masked_fill(drop, -1e4)
    nll = -torch.diagonal(logits.log_softmax(-1), dim1=-2, dim2=-1)  # (B, n)
    nll = torch.where(ok, nll, torch.zeros_like(nll))
    count = ok.sum(-1)
    loss = nll.sum(-1) / count.clamp(min=1)
    return torch.where(count >= 2, loss, torch.zeros_like(loss))


__all__ = [
    "RPRB_ROBUST_PX",
    "pab_beta",
    "pab_loss",
    "point_contrast_loss",
    "point_costs",
    "robust_distance",
    "reprojection_loss",
    "sample_satellite",
    "weighted_distance",
]

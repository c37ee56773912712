"""The plain formulation of one pyramid level of the RPRB (SIBCL, ICRA 2023, eqs. 5-7).

A level's satellite feature map covers the whole ``S x S`` crop: crop pixel ``uv`` is feature
pixel ``uv_l = (uv + 0.5) Ws / S - 0.5`` (:func:`level_scale`). :func:`residuals` projects the
levelled LiDAR points with a pose (``sibcl_fg.geometry.satellite`` conventions) and forms the
residuals ``r_i = F_sat[uv_i(P)] - f_grd_i`` (eq. 5, :func:`bilinear_sample`, with its exact
derivative), the weights ``w_i = A_sat[uv_i(P)] a_grd_i`` (eq. 6) and the factored Jacobian
``J_i = dF/duv . duv/dP`` (eq. 7, :class:`FactoredJacobian`); :func:`build_system` the
Gauss-Newton system ``H = J^T W J``, ``g = J^T W r`` with the robust weights. The solver runs
the fast equivalent (:mod:`sibcl_fg.solver.level_system`); this is the reference the tests
check it against, and check against autograd.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sibcl_fg.geometry.satellite import J_uv_pose, SatelliteProjection, body_to_sat_uv

from .robust import RobustCost, get_robust_cost


@dataclass
class LevelInput:
    """One pyramid level. The feature map covers the whole ``S x S`` satellite crop: crop pixel
    ``uv`` is feature pixel ``uv_l = (uv + 0.5) * (Ws / S) - 0.5``."""

    F_sat: Tensor  # (B, C, Hs, Ws) satellite features, each pixel L2-normalised
    A_sat: Tensor  # (B, 1, Hs, Ws) satellite attention in [0, 1]
    f_grd: Tensor  # (B, N, C) ground features at the points' image projections
    a_grd: Tensor  # (B, N) ground attention at the points
    grd_valid: Tensor  # (B, N) bool, point projects inside the ground image (and points_mask)


@dataclass
class FactoredJacobian:
    """``J_i = G_i @ J_uv_i`` (eq. 7) without materialising it: ``G = dF/duv_l`` (B, N, C, 2)
    in feature pixels, ``J_uv = d uv_l / d(east, north, yaw)`` (B, N, 2, 3)."""

    G: Tensor
    J_uv: Tensor

    def materialize(self) -> Tensor:
        """(B, N, C, 3) = dr / d(east, north, yaw)."""
        return self.G @ self.J_uv


def level_scale(feature_hw: tuple[int, int], sat_size_px: int) -> tuple[float, float]:
    """(s_u, s_v) = (Ws / S, Hs / S): crop pixels -> feature pixels, ``uv_l = (uv+0.5) s - 0.5``."""
    Hs, Ws = feature_hw
    return Ws / float(sat_size_px), Hs / float(sat_size_px)


def bilinear_sample(fmap: Tensor, uv: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Bilinear lookup with its exact derivative.

    ``fmap`` (B, C, H, W), ``uv`` (B, N, 2) pixel coordinates (pixel centres at integers).
    Returns ``F`` (B, N, C), ``G = dF/duv`` (B, N, C, 2) from the same 4 gathered neighbours,
    and ``inside`` (B, N): all 4 neighbours inside the map (``0 <= u <= W-1``, ``0 <= v <= H-1``).
    Outside points are clamped to the border (finite values; callers mask them).
    """
    B, C, H, W = fmap.shape
    hi = torch.tensor([W - 1.0, H - 1.0], dtype=uv.dtype, device=uv.device)
    uvc = torch.minimum(torch.clamp(torch.nan_to_num(uv, 0.0, 0.0, 0.0), min=0.0), hi)
    inside = ((uv >= 0) & (uv <= hi)).all(-1)
    x0 = torch.minimum(uvc.floor(), (hi - 1).clamp(min=0))
    f = uvc - x0
    fx, fy = f[..., 0:1], f[..., 1:2]  # (B, N, 1)
    x0l = x0.long()
    base = x0l[..., 0] + x0l[..., 1] * W  # (B, N)
    dx, dy = (1 if W > 1 else 0), (W if H > 1 else 0)
    idx = torch.stack([base, base + dx, base + dy, base + dx + dy], -1)  # (B, N, 4)
    N = uv.shape[1]
    X = torch.gather(fmap.reshape(B, C, H * W), 2, idx.reshape(B, 1, 4 * N).expand(B, C, 4 * N))
    X = X.reshape(B, C, N, 4).permute(0, 2, 1, 3)  # (B, N, C, 4): f00, f10, f01, f11
    f00, f10, f01, f11 = X.unbind(-1)
    F = (1 - fx) * (1 - fy) * f00 + fx * (1 - fy) * f10 + (1 - fx) * fy * f01 + fx * fy * f11
    Gu = (1 - fy) * (f10 - f00) + fy * (f11 - f01)
    Gv = (1 - fx) * (f01 - f00) + fx * (f11 - f10)
    return F, torch.stack([Gu, Gv], -1), inside


def _to_level(
    uv: Tensor, J: Tensor, hw: tuple[int, int], sat_size_px: int
) -> tuple[Tensor, Tensor]:
    s_u, s_v = level_scale(hw, sat_size_px)
    s = torch.tensor([s_u, s_v], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) * s - 0.5, J * s[:, None]


def residuals(
    level: LevelInput,
    points: Tensor,
    pose: Tensor,
    proj: SatelliteProjection,
    sat_size_px: int,
) -> tuple[Tensor, FactoredJacobian, Tensor, Tensor]:
    """Residuals (eq. 5), factored Jacobian (eq. 7), weights (eq. 6) and validity of a level.

    ``points`` (B, N, 3) levelled IMU frame, ``pose`` (B, 3). Returns ``r`` (B, N, C),
    ``FactoredJacobian`` (``G`` (B, N, C, 2), ``J_uv`` (B, N, 2, 3)), ``w = A_sat[uv] a_grd``
    (B, N) (zero where not valid; no robust factor) and ``valid`` (B, N) = inside the feature
    map and ``grd_valid``. Invalid points have ``r = 0`` and ``G = 0``.
    """
    hw = tuple(level.F_sat.shape[-2:])
    uv = body_to_sat_uv(points, pose, proj)
    Juv = J_uv_pose(points, pose, proj)
    uv_l, Juv_l = _to_level(uv, Juv, hw, sat_size_px)
    F, G, inside = bilinear_sample(level.F_sat, uv_l)
    A, _, _ = bilinear_sample(level.A_sat, uv_l)
    valid = inside & level.grd_valid.bool()
    vf = valid.to(F.dtype)
    r = (F - level.f_grd) * vf[..., None]
    G = G * vf[..., None, None]
    w = A[..., 0] * level.a_grd * vf
    return r, FactoredJacobian(G, Juv_l), w, valid


def build_system(
    r: Tensor,
    J: Tensor | FactoredJacobian,
    w: Tensor,
    robust: str | RobustCost = "barron",
    scale: float = 0.1,
) -> tuple[Tensor, Tensor, Tensor]:
    """``H = J^T W J`` (B, 3, 3), ``g = J^T W r`` (B, 3) with ``W = diag(w rho'(||r||^2))`` (eq. 7)
    and the cost ``sum_i w_i rho(||r_i||^2)`` (B,). ``J`` is (B, N, C, 3) or factored (then
    ``H = sum_i W_i J_uv^T (G^T G) J_uv``, ``g = sum_i W_i J_uv^T (G^T r)``)."""
    cost_fn = get_robust_cost(robust)
    s = (r * r).sum(-1)
    rho, rho_p = cost_fn(s, scale)
    Wt = w * rho_p
    if isinstance(J, FactoredJacobian):
        GtG = torch.einsum("bnci,bncj->bnij", J.G, J.G)
        Gtr = torch.einsum("bnci,bnc->bni", J.G, r)
        H = torch.einsum("bn,bnki,bnkl,bnlj->bij", Wt, J.J_uv, GtG, J.J_uv)
        g = torch.einsum("bn,bnki,bnk->bi", Wt, J.J_uv, Gtr)
    else:
        H = torch.einsum("bn,bnci,bncj->bij", Wt, J, J)
        g = torch.einsum("bn,bnci,bnc->bi", Wt, J, r)
    return H, g, (w * rho).sum(-1)


__all__ = [
    "FactoredJacobian",
    "LevelInput",
    "bilinear_sample",
    "build_system",
    "level_scale",
    "residuals",
]

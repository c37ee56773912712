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
unit feature noise, for the fusion issue to calibrate.

Speed (``LevelSystem``). A point's 6 system scalars (``r.r``, ``r.Gu``, ``r.Gv``, ``Gu.Gu``,
``Gu.Gv``, ``Gv.Gv`` with ``G = dF/duv``) and its interpolated attention are polynomials of
degree <= 2 in the bilinear fractions ``(fx, fy)`` whose coefficients are linear in the 5x5
Gram matrix of its 4 neighbour features and its ground feature. They are cached per point
(planar, ``(B, 63, N)``) and recomputed -- one gather of the 4 neighbour rows and one batched
5x5 Gram -- only for the points whose cell changed since the previous iteration, so an
iteration costs O(N) (a Horner evaluation) instead of O(N C) once a level settles. ``J`` is
never materialised: ``H`` and ``g`` come from one batched product of the weighted scalars with
the per-point pose monomials ``(1, a, b) x (1, a, b)`` (``(a, b) = -(R p)_(y, x)``, the yaw
lever arm). The public functions ``residuals`` / ``build_system`` are the plain formulation
(the tests check the fast path against them, and them against autograd).

Feature maps are best passed channels-last (``F.contiguous(memory_format=torch.channels_last)``):
a pixel's C features are then one contiguous row and the neighbour gather one
``index_select``. NCHW maps work through a strided view (about 1.5x slower overall at the
benchmark size; converting them would cost more than it saves). Everything is differentiable:
training backprops through all iterations into the maps, the attentions, the ground features
and the damping parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from sibcl_fg.geometry.satellite import J_uv_pose, SatelliteProjection, body_to_sat_uv

from .robust import RobustCost, get_robust_cost, get_robust_weight

# --------------------------------------------------------------------------------------------
# Configuration and data containers (the issue-5 API contract)
# --------------------------------------------------------------------------------------------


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
class SolverResult:
    pose: Tensor  # (B, 3) east, north, yaw (rad)
    failed: Tensor  # (B,) bool
    covariance: Tensor  # (B, 3, 3) inverse final Hessian (m^2, m rad, rad^2); inf diag if failed
    iterates: list[Tensor] = field(default_factory=list)  # (B, 3) after every iteration
    level_poses: list[Tensor] = field(default_factory=list)  # (B, 3) at the end of each level
    cost: Tensor | None = None  # (B,) final weighted robust cost sum_i w_i rho(||r_i||^2)
    iterations: list[int] = field(default_factory=list)  # iterations run per level (diagnostic)
    n_valid: Tensor | None = None  # (B,) points valid at the final pose on the finest level


@dataclass
class FactoredJacobian:
    """``J_i = G_i @ J_uv_i`` (eq. 7) without materialising it: ``G = dF/duv_l`` (B, N, C, 2)
    in feature pixels, ``J_uv = d uv_l / d(east, north, yaw)`` (B, N, 2, 3)."""

    G: Tensor
    J_uv: Tensor

    def materialize(self) -> Tensor:
        """(B, N, C, 3) = dr / d(east, north, yaw)."""
        return self.G @ self.J_uv


# --------------------------------------------------------------------------------------------
# Plain formulation (reference; also the public, tested API)
# --------------------------------------------------------------------------------------------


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
# Fast path
# --------------------------------------------------------------------------------------------

# Bilinear coefficient vectors over the 5 per-point vectors (f00, f10, f01, f11, f_grd) as
# polynomials in m1 = (1, fx, fy, fx fy): r = F - f_grd, Gu = dF/dfx, Gv = dF/dfy.
_EX = (0, 1, 0, 1)
_EY = (0, 0, 1, 1)
_L = {
    "r": np.array([[1, -1, -1, 1], [0, 1, 0, -1], [0, 0, 1, -1], [0, 0, 0, 1], [-1, 0, 0, 0]]),
    "u": np.array([[-1, 0, 1, 0], [1, 0, -1, 0], [0, 0, -1, 0], [0, 0, 1, 0], [0, 0, 0, 0]]),
    "v": np.array([[-1, 1, 0, 0], [0, -1, 0, 0], [1, -1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]]),
}
_PAIRS = (("r", "r"), ("r", "u"), ("r", "v"), ("u", "u"), ("u", "v"), ("v", "v"))
N_QUANT = 7  # rr, ru, rv, uu, uv, vv, attention


def _coefficient_map() -> np.ndarray:
    """(29, 63): per-point features -> coefficients of the 7 quantities on the monomials
    ``fx^i fy^j``, columns ordered ``(j, quantity, i)`` (the layout of the Horner evaluation).

    Features: the 5x5 Gram of (f00, f10, f01, f11, f_grd) (row-major, 25) and the 4 neighbour
    attentions (times a_grd).
    """
    Z = np.zeros((5, 5, N_QUANT, 3, 3))  # [k, l, q, i, j]
    for q, (a_name, b_name) in enumerate(_PAIRS):
        La, Lb = _L[a_name], _L[b_name]
        for a in range(4):
            for b in range(4):
                Z[:, :, q, _EX[a] + _EX[b], _EY[a] + _EY[b]] += np.outer(La[:, a], Lb[:, b])
    ZA = np.zeros((4, N_QUANT, 3, 3))
    for k in range(4):
        for a in range(4):
            ZA[k, 6, _EX[a], _EY[a]] += _L["r"][k, a]
    rows = [Z[k, l] for k in range(5) for l in range(5)] + [ZA[k] for k in range(4)]
    return np.stack([r.transpose(2, 0, 1).reshape(-1) for r in rows])  # (q, i, j) -> (j, q, i)


def _assembly_map() -> np.ndarray:
    """(6 * 9, 13): the weighted sums M[q, m] = sum_i W_i q_i t_m(i), t = (a, b, 1) x (a, b, 1)
    (index 3 j + k of t_j t_k) -> H (9, row-major), g (3), sum W r.r (1)."""
    T = {"aa": 0, "ab": 1, "a": 2, "bb": 4, "b": 5, "1": 8}
    Q = {"rr": 0, "ru": 1, "rv": 2, "uu": 3, "uv": 4, "vv": 5}
    A = np.zeros((6, 9, 13))

    def put(out: int, terms: list[tuple[float, str, str]]) -> None:
        for coef, q, t in terms:
            A[Q[q], T[t], out] += coef

    # J_pose = [Gu, -Gv, a Gu + b Gv] with G per metre (after the k scaling)
    h = {
        (0, 0): [(1, "uu", "1")],
        (0, 1): [(-1, "uv", "1")],
        (0, 2): [(1, "uu", "a"), (1, "uv", "b")],
        (1, 1): [(1, "vv", "1")],
        (1, 2): [(-1, "uv", "a"), (-1, "vv", "b")],
        (2, 2): [(1, "uu", "aa"), (2, "uv", "ab"), (1, "vv", "bb")],
    }
    for (i, j), terms in h.items():
        put(3 * i + j, terms)
        if i != j:
            put(3 * j + i, terms)
    put(9, [(1, "ru", "1")])
    put(10, [(-1, "rv", "1")])
    put(11, [(1, "ru", "a"), (1, "rv", "b")])
    put(12, [(1, "rr", "1")])
    return A.reshape(54, 13)


_Z = _coefficient_map()
_ASSEMBLY = _assembly_map()
_CHUNK = 8192  # points per gather (bounded temporaries)


class LevelEval:
    """The Gauss-Newton system of a level at one pose (``finite`` is computed on demand)."""

    def __init__(self, H: Tensor, g: Tensor, n_valid: Tensor, cost: Tensor | None = None):
        self.H = H  # (B, 3, 3)
        self.g = g  # (B, 3)
        self.n_valid = n_valid  # (B,) valid points
        self.cost = cost  # (B,) sum_i w_i rho(||r_i||^2), when asked

    @property
    def finite(self) -> Tensor:
        """(B,) bool: H and g finite."""
        return torch.isfinite(self.H).all(-1).all(-1) & torch.isfinite(self.g).all(-1)


class LevelSystem:
    """Precomputed state of one level for fast repeated ``evaluate(pose)`` (see module doc).

    ``points`` (B, N, 3), ``mask`` (B, N) bool (points_mask; combined with ``grd_valid``).
    ``bad_input`` (B,): non-finite ground features / attention at a usable point, or a
    non-finite projection (those elements are sanitised here and must be marked failed).
    Per-point data are kept planar, (B, k, N), so that every elementwise op runs over N.
    """

    def __init__(
        self,
        level: LevelInput,
        points: Tensor,
        mask: Tensor,
        proj: SatelliteProjection,
        sat_size_px: int,
        robust: str | RobustCost = "barron",
        scale: float = 0.1,
        workspace: dict | None = None,
    ) -> None:
        F = level.F_sat
        B, C, Hs, Ws = F.shape
        N = points.shape[1]
        dt, dev = points.dtype, points.device
        if Hs < 2 or Ws < 2:
            raise ValueError(f"feature maps must be at least 2x2, got {Hs}x{Ws}")
        if tuple(level.f_grd.shape) != (B, N, C):
            raise ValueError(f"f_grd must be {(B, N, C)}, got {tuple(level.f_grd.shape)}")
        if tuple(level.A_sat.shape) != (B, 1, Hs, Ws):
            raise ValueError(f"A_sat must be {(B, 1, Hs, Ws)}, got {tuple(level.A_sat.shape)}")
        self.B, self.N, self.C, self.H, self.W = B, N, C, Hs, Ws
        kw = {"dtype": dt, "device": dev}
        self.cost_fn = get_robust_cost(robust)
        self.weight_fn = get_robust_weight(robust)
        # Barron / Cauchy: w rho'(s) = w / (1 + s k), two ops in the inner loop
        k_rat = {"barron": 0.5, "cauchy": 1.0}.get(robust) if isinstance(robust, str) else None
        self.k_rat = None if k_rat is None else torch.tensor(k_rat / float(scale) ** 2, **kw)
        self.one = torch.ones((), dtype=dt, device=dev)
        self.scale = float(scale)

        # ground side, sanitised: a non-finite usable value fails its element
        usable = mask.bool() & level.grd_valid.bool()
        f_grd, a_grd = level.f_grd.to(dt), level.a_grd.to(dt)
        gg = torch.linalg.vector_norm(f_grd, dim=-1) ** 2  # one pass; inf / nan if any is
        f_ok = torch.isfinite(gg + a_grd)
        pdata = proj.data.to(dt)
        if pdata.ndim == 1:
            pdata = pdata.expand(B, 5)
        bad = (usable & ~f_ok).any(-1) | ~torch.isfinite(pdata).all(-1)
        if not bool(f_ok.all()):
            f_grd = torch.where(f_ok[..., None], f_grd, torch.zeros_like(f_grd))
            f_grd = torch.nan_to_num(f_grd, nan=0.0, posinf=0.0, neginf=0.0)
            a_grd = torch.where(f_ok, torch.nan_to_num(a_grd), torch.zeros_like(a_grd))
            gg = torch.where(f_ok, gg, torch.zeros_like(gg))
        if bool(bad.any()):
            pdata = torch.where(bad[:, None], torch.tensor([1.0, 1, 1, 0, 0], **kw), pdata)
        self.bad_input = bad
        self.usable = usable & ~bad[:, None]
        self.a_eff_flat = (a_grd * self.usable.to(dt)).reshape(B * N)
        self.g_flat = f_grd.reshape(B * N, C)
        self.gg = gg.reshape(B * N)

        # satellite side: one row of C features per pixel, a view (contiguous rows for a
        # channels-last map; strided rows, slower gathers, for NCHW: copying is slower still)
        self.F_rows = F.to(dt).permute(0, 2, 3, 1).reshape(B * Hs * Ws, C)
        A = level.A_sat.to(dt).reshape(B, Hs, Ws)
        self.A_flat = A.reshape(B * Hs * Ws)
        self.offs4 = torch.tensor([0, 1, Ws, Ws + 1], device=dev)

        # geometry: (u, v, a, b, 1) = K(pose) (px, py, 1), K linear in z = (cos, sin, e, n, 1)
        s_u, s_v = Ws / float(sat_size_px), Hs / float(sat_size_px)
        gamma, c = pdata[:, 2], pdata[:, 3:5]
        k_u, k_v = s_u / gamma, s_v / gamma
        o_u, o_v = (c[:, 0] + 0.5) * s_u - 0.5, (c[:, 1] + 0.5) * s_v - 0.5
        basis = torch.zeros(B, 5, 5, 3, **kw)  # [z, output row, input (px, py, 1)]
        basis[:, 0, 0, 0] = k_u  # u = k_u (cos px - sin py + e) + o_u
        basis[:, 1, 0, 1] = -k_u
        basis[:, 2, 0, 2] = k_u
        basis[:, 4, 0, 2] = o_u
        basis[:, 1, 1, 0] = -k_v  # v = -k_v (sin px + cos py + n) + o_v
        basis[:, 0, 1, 1] = -k_v
        basis[:, 3, 1, 2] = -k_v
        basis[:, 4, 1, 2] = o_v
        basis[:, 1, 2, 0] = -1.0  # a = -(sin px + cos py): d x_enu / d yaw
        basis[:, 0, 2, 1] = -1.0
        basis[:, 0, 3, 0] = -1.0  # b = -(cos px - sin py): -d y_enu / d yaw
        basis[:, 1, 3, 1] = 1.0
        basis[:, 4, 4, 2] = 1.0  # 1
        self.basis = basis.reshape(B, 5, 15)
        # unusable points are parked 1000 km away: never inside a map, so that ``inside``
        # alone is the validity (and their weight exactly zero)
        park = torch.tensor([1e6, 0.0, 0.0], **kw)
        ok_pt = self.usable[..., None] & (points.abs() < 1e5)  # finite and sane (100 km)
        pts = torch.where(ok_pt.all(-1, keepdim=True), points.to(dt), park)
        P3 = torch.cat([pts[..., :2], torch.ones_like(pts[..., :1])], -1)
        self.P3 = P3.transpose(1, 2).contiguous()  # (B, 3, N)
        self.phase = torch.tensor([0.0, math.pi / 2], **kw)  # cos(yaw - phase) = (cos, sin)
        self.z_one = torch.ones(B, 1, **kw)
        # (rr, ru, rv, uu, uv, vv): feature-pixel gradients -> per metre, folded into assembly
        one = torch.ones_like(k_u)
        kq = torch.stack([one, k_u, k_v, k_u * k_u, k_u * k_v, k_v * k_v], -1)  # (B, 6)
        asm = torch.as_tensor(_ASSEMBLY, **kw).reshape(6, 9, 13)
        self.assembly = (kq[:, :, None, None] * asm).reshape(B, 54, 13)
        self.lo2 = torch.zeros(1, 2, 1, **kw)
        self.hi2 = torch.tensor([Ws - 1.0, Hs - 1.0], **kw).reshape(1, 2, 1)
        self.cell_hi2 = self.hi2 - 1.0
        # flat cell ids u0 + Ws v0 + b Hs Ws, exact in the point dtype below 2^mantissa
        exact = {torch.float64: 2**53, torch.float32: 2**24}.get(dt, 2**11)
        cdt = dt if B * Hs * Ws < exact else torch.float64
        self.cell_dtype = cdt
        self.base = (torch.arange(B, device=dev, dtype=cdt) * float(Hs * Ws))[:, None, None]
        self.stride = torch.tensor([1.0, float(Ws)], device=dev, dtype=cdt).expand(B, 1, 2)
        self.Z = torch.as_tensor(_Z, **kw)
        self.Zt = self.Z.t().contiguous()
        self.slot_offset = torch.arange(63, device=dev) * N  # coefficient slot strides
        self.cell: Tensor | None = None  # (B, N) cached cell ids
        self.coef: Tensor | None = None  # (B, 3, 7, 3, N) cached coefficients [j, q, i]
        # gather workspace of the no-grad path, shared across levels and calls (no first-touch
        # page faults): ``workspace["gather"]``; it holds all f_grd rows after a full gather
        self.workspace = {} if workspace is None else workspace
        self._g_resident = False
        self.n_gathered = 0  # diagnostic: points whose cell was (re)computed

    def _features(self, cl: Tensor, pid: Tensor | None) -> Tensor:
        """(n, 29): the Gram of (f00, f10, f01, f11, f_grd) and the neighbour attentions times
        a_grd of the points ``pid`` (None: all) whose top-left neighbour has pixel id ``cl``."""
        n, C = cl.shape[0], self.C
        idx4 = cl[None, :] + self.offs4[:, None]  # (4, n)
        g = self.g_flat if pid is None else self.g_flat.index_select(0, pid)
        a = self.a_eff_flat if pid is None else self.a_eff_flat.index_select(0, pid)
        grad = torch.is_grad_enabled() and (self.g_flat.requires_grad or self.F_rows.requires_grad)
        if not grad:
            # gather straight into a (5, n, C) workspace: 4 neighbour rows, then f_grd
            size = 5 * n * C
            buf = self.workspace.get("gather")
            if buf is None or buf.numel() < size or buf.dtype != g.dtype or buf.device != g.device:
                buf = self.workspace["gather"] = torch.empty(size, dtype=g.dtype, device=g.device)
                self._g_resident = False
            Y = buf[:size].view(5, n, C)
            torch.index_select(self.F_rows, 0, idx4.reshape(-1), out=Y[:4].view(4 * n, C))
            if pid is not None or not self._g_resident:  # f_grd rows stay between full gathers
                Y[4].copy_(g)
                self._g_resident = pid is None
        else:
            X = self.F_rows.index_select(0, idx4.reshape(-1)).view(4, n, C)
            Y = torch.cat([X, g[None]], 0)
        Yp = Y.permute(1, 0, 2)  # (n, 5, C) strided view, no copy
        G = torch.bmm(Yp, Yp.transpose(1, 2)).reshape(n, 25)
        return torch.cat([G, self.A_flat[idx4].t() * a[:, None]], 1)

    def _all_features(self, cl: Tensor, pid: Tensor | None) -> Tensor:
        """(n, 29) features, gathered in chunks of bounded size."""
        n = cl.shape[0]
        if n <= _CHUNK:
            return self._features(cl, pid)
        if pid is None:
            pid = torch.arange(n, device=cl.device)
        parts = [
            self._features(cl[i : i + _CHUNK], pid[i : i + _CHUNK]) for i in range(0, n, _CHUNK)
        ]
        return torch.cat(parts)

    def _update_coefficients(self, cell: Tensor) -> None:
        """Recompute the cached coefficients of the points whose cell changed."""
        B, N = self.B, self.N
        if self.cell is not None:
            changed = cell != self.cell
            n_changed = int(changed.sum())
            if n_changed == 0:
                return
        else:
            n_changed = B * N
        self.n_gathered += n_changed
        self.cell = cell
        if 2 * n_changed >= B * N:  # most points: recompute all (no scatter)
            feat = self._all_features(cell.reshape(-1).long(), None).view(B, N, 29)
            self.coef = torch.matmul(self.Zt, feat.transpose(1, 2)).view(B, 3, 7, 3, N)
            return
        bi, ni = changed.nonzero(as_tuple=True)
        sub = self._all_features(cell[bi, ni].long(), bi * N + ni) @ self.Z  # (n, 63)
        lin = ((bi * (63 * N) + ni)[:, None] + self.slot_offset).reshape(-1)  # flat (n * 63)
        flat = self.coef.reshape(-1)
        if torch.is_grad_enabled() and (sub.requires_grad or flat.requires_grad):
            self.coef = flat.index_copy(0, lin, sub.reshape(-1)).view(B, 3, 7, 3, N)
        else:
            flat.index_copy_(0, lin, sub.reshape(-1))

    def evaluate(self, pose: Tensor, need_cost: bool = False) -> LevelEval:
        """The Gauss-Newton system at ``pose`` (B, 3) (no damping)."""
        B, N = self.B, self.N
        z = torch.cat([torch.cos(pose[:, 2:] - self.phase), pose[:, :2], self.z_one], 1)
        K = torch.bmm(z[:, None, :], self.basis).reshape(B, 5, 3)
        geo = torch.bmm(K, self.P3)  # (B, 5, N): u, v, a, b, 1
        uv = geo[:, :2]
        uvc = torch.clamp(uv, self.lo2, self.hi2)
        inside = (uvc == uv).all(1)
        x0 = torch.minimum(uvc.floor(), self.cell_hi2)
        cell = torch.baddbmm(self.base, self.stride, x0.to(self.cell_dtype)).reshape(B, N)
        self._update_coefficients(cell)

        frac = uvc - x0  # (B, 2, N) in [0, 1]
        # Horner: c[j, q, i] -> sum_j fy^j c (B, 7, 3, N) -> sum_i fx^i (.) = qs (B, 7, N)
        c, fy, fx = self.coef, frac[:, 1, None, None], frac[:, 0, None]
        t = torch.addcmul(c[:, 0], fy, torch.addcmul(c[:, 1], fy, c[:, 2]))
        qs = torch.addcmul(t[:, :, 0], fx, torch.addcmul(t[:, :, 1], fx, t[:, :, 2]))
        w_att = qs[:, 6] * inside  # A_sat[uv] a_grd (a_grd is folded into the coefficients)
        if self.k_rat is not None:
            Wt = w_att / torch.addcmul(self.one, qs[:, 0], self.k_rat)
        else:
            Wt = w_att * self.weight_fn(qs[:, 0], self.scale)
        t3 = geo[:, 2:]
        tt = (t3[:, :, None] * t3[:, None]).reshape(B, 9, N)
        M = torch.bmm(qs[:, :6] * Wt[:, None], tt.transpose(1, 2))  # (B, 6, 9)
        out = torch.bmm(M.reshape(B, 1, 54), self.assembly).reshape(B, 13)
        cost = None
        if need_cost:
            cost = (w_att * self.cost_fn(qs[:, 0], self.scale)[0]).sum(-1)
        return LevelEval(
            H=out[:, :9].reshape(B, 3, 3),
            g=out[:, 9:12],
            n_valid=inside.sum(-1),
            cost=cost,
        )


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
        early = self.early_stopping
        thr_t, thr_r, max_t = cfg.stop_trans_m, cfg.stop_rot_rad, cfg.max_step_m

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
            active = ~failed
            active_f = active[:, None].to(dt)
            lam = lams[li]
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

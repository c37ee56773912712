"""Exhaustive coarse pose search: every yaw bin and every shift of the prior window at once.

Before the LM refines a pose it needs a start inside the basin of the right minimum; from the
paper's prior (+-10 m, +-30 deg) a coarse-to-fine LM often walks into a wrong one. The search
scores a regular volume of poses around the prior,

    pose(k, j, i) = (east_0 + i * step_m, north_0 - j * step_m, yaw_0 + yaw_k),

with the same matching term the LM minimises at the coarse level, turned into a similarity:

    score(P) = sum_i w_i <f_i, (A F)[uv_i(P)]> / sum_i w_i,

``f_i`` the ground feature and ``w_i`` the ground attention of point ``i``, ``F`` the (unit)
satellite features and ``A`` their attention, sampled bilinearly (a residual
``||F - f||^2 = 2 - 2 <F, f>`` for unit vectors, so a high score is a low cost).

Speed. The score is linear in the satellite map, so the per-point similarity with every cell
of the coarse level is one matrix product, ``Sim = (w f) (A F)`` of shape ``(B, M, Hs Ws)``
(M search points; 32 x 32 cells for a 512 px crop at stride 16). ``Sim`` is upsampled by
``upsample`` (bilinear, pixel-centre convention), which is the bilinear interpolation of
``A F`` at the lattice nodes; every point is snapped to the nearest lattice node under each
yaw, and the score of all shifts of one yaw is the sum over points of a ``(2R+1)^2`` window of
its ``Sim`` row: one gather. Cost ~ M C Hs Ws + K M (2R+1)^2; no per-pose Python loop.

Outputs: the volume of logits ``score / tau``, its log-probabilities (softmax over the whole
volume), the top-k local maxima (non-maximum suppression over the 3 x 3 x 3 neighbourhood)
with a sub-bin refinement of each (a parabola through the neighbours along each axis), the
probability mass around the best peak and the ratio of the two best modes (confidence), and a
covariance from the second moments of the probability around the best peak. Everything is
batched; an element with fewer than ``min_points`` usable points is ``failed`` (its poses are
the prior), nothing raises.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from sibcl_fg.config import check_range
from sibcl_fg.errors import ConfigError
from sibcl_fg.geometry.satellite import SatelliteProjection, body_to_sat_uv

MAX_WINDOW_M = 1000.0
"""m: the widest ``search.window_m`` (half side; the paper's prior box is +-10 m)."""
MAX_UPSAMPLE = 16
"""The most lattice nodes a coarse cell on each axis (``search.upsample``)."""
MAX_POINTS = 1_000_000
"""The most points the search scores (``search.n_points``)."""
MAX_TOP_K = 1000
"""The most hypotheses the search returns (``search.top_k``)."""


@dataclass
class SearchConfig:
    """The exhaustive search (used when the model's ``mode`` is ``search``)."""

    window_m: float = 10.0  # m, half side of the translation window around the prior
    window_yaw_deg: float = 30.0  # deg, half range of the yaw bins around the prior
    yaw_step_deg: float = 2.5  # deg, spacing of the yaw bins
    upsample: int = 2  # lattice nodes per coarse cell (step = stride * gamma / upsample m)
    n_points: int = 512  # points scored (the first valid ones of the sample's random draw)
    top_k: int = 3  # hypotheses returned (local maxima, best first)
    refine_top_k: int = 1  # hypotheses the LM refines (the lowest final cost wins)
    min_points: int = 10  # fewer usable points -> failed
    tau_init: float = 0.02  # initial temperature of the softmax (learned)
    peak_radius: int = 1  # lattice nodes / yaw bins of the neighbourhood of the peak mass

    def __post_init__(self) -> None:
        # sizes with an upper bound: 1e12 would blow up the volume's memory or time
        check_range("search.window_m", self.window_m, gt=0, le=MAX_WINDOW_M)
        check_range("search.window_yaw_deg", self.window_yaw_deg, ge=0, le=180)
        check_range("search.yaw_step_deg", self.yaw_step_deg, gt=0)
        check_range("search.upsample", self.upsample, ge=1, le=MAX_UPSAMPLE)
        check_range("search.n_points", self.n_points, ge=1, le=MAX_POINTS)
        check_range("search.top_k", self.top_k, ge=1, le=MAX_TOP_K)
        if not 1 <= self.refine_top_k <= self.top_k:
            raise ConfigError(
                f"search.refine_top_k: must be >= 1 and <= top_k ({self.top_k}), "
                f"got {self.refine_top_k!r}"
            )
        check_range("search.min_points", self.min_points, ge=1)
        check_range("search.tau_init", self.tau_init, gt=0)
        check_range("search.peak_radius", self.peak_radius, ge=0)

    def yaw_offsets_rad(self) -> Tensor:
        """(K,) yaw offsets from the prior, symmetric, 0 included."""
        n = int(math.floor(self.window_yaw_deg / self.yaw_step_deg + 1e-9))
        return torch.arange(-n, n + 1, dtype=torch.float64) * math.radians(self.yaw_step_deg)


@dataclass
class SearchResult:
    """Batched outcome of :func:`pose_search` (leading dim B)."""

    logits: Tensor  # (B, K, W, W) score / tau; rows j = south steps, columns i = east steps
    log_prob: Tensor  # (B, K, W, W) log-softmax of logits over the whole volume
    poses: Tensor  # (B, k, 3) east, north, yaw of the top-k maxima (sub-bin refined), best first
    peak_logits: Tensor  # (B, k) logits of those maxima (-inf when fewer maxima exist)
    peak_mass: Tensor  # (B,) probability within peak_radius of the best maximum
    mode_ratio: Tensor  # (B,) exp(logit_2nd - logit_best) in [0, 1] (0 with one mode)
    covariance: Tensor  # (B, 3, 3) m^2, m rad, rad^2: second moments around the best maximum
    failed: Tensor  # (B,) bool
    n_points: Tensor  # (B,) points scored
    step_m: Tensor  # (B,) m, lattice spacing
    yaw_offsets: Tensor  # (K,) rad
    radius: int  # R: shifts -R..R lattice steps on each axis


def lattice_step_m(proj: SatelliteProjection, stride_px: float, upsample: int) -> Tensor:
    """(B,) m between lattice nodes: ``stride_px * gamma / upsample``."""
    return proj.gamma * float(stride_px) / float(upsample)


def window_radius(window_m: float, step_m: float) -> int:
    """Lattice steps R so that ``R * step_m >= window_m``."""
    return int(math.ceil(window_m / step_m - 1e-9))


def select_points(valid: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """Indices ``(B, m)`` of the first ``m`` valid points of each element (valid first, stable
    order) and their validity ``(B, m)``."""
    m = min(int(m), valid.shape[-1])
    order = torch.argsort((~valid).to(torch.int8), dim=-1, stable=True)[:, :m]
    return order, torch.gather(valid, 1, order)


def similarity(f: Tensor, w: Tensor, G: Tensor) -> Tensor:
    """``(B, M, Hs, Ws)``: ``w_i <f_i, G>`` for every point and cell of the (attention-weighted)
    map ``G = A F`` ``(B, C, Hs, Ws)``."""
    B, C, Hs, Ws = G.shape
    sim = torch.bmm((f * w[..., None]).to(G.dtype), G.reshape(B, C, Hs * Ws))
    return sim.reshape(B, -1, Hs, Ws)


def _upsample(sim: Tensor, factor: int) -> Tensor:
    if factor == 1:
        return sim
    return F.interpolate(sim, scale_factor=factor, mode="bilinear", align_corners=False)


def _window_scores(sim_up: Tensor, nodes: Tensor, ok: Tensor, radius: int) -> Tensor:
    """Sum over points of a ``(2R+1)^2`` window of each point's similarity row.

    ``sim_up`` (B, M, Hl, Wl); ``nodes`` (B, K, M, 2) integer lattice (u, v) of the points
    under each yaw at zero shift; ``ok`` (B, M). Returns (B, K, 2R+1, 2R+1) indexed
    ``[dv + R, du + R]``; nodes outside the lattice contribute 0.
    """
    B, M, Hl, Wl = sim_up.shape
    K = nodes.shape[1]
    R = int(radius)
    # a window of a node within R of the map stays inside the padded map, and the window
    # centred at (R, R) reads padding only: unused points are sent there
    pad = 2 * R + 1
    sp = F.pad(sim_up, (pad, pad, pad, pad))  # zeros around: outside the map scores 0
    Hp, Wp = Hl + 2 * pad, Wl + 2 * pad
    nu, nv = nodes[..., 0], nodes[..., 1]
    far = (nu < -R) | (nu > Wl - 1 + R) | (nv < -R) | (nv > Hl - 1 + R)  # window all outside
    base = (nv.clamp(-R, Hl - 1 + R) + pad) * Wp + nu.clamp(-R, Wl - 1 + R) + pad  # (B, K, M)
    unused = far | ~ok[:, None, :]
    base = torch.where(unused, torch.full_like(base, R * Wp + R), base)
    d = torch.arange(-R, R + 1, device=sim_up.device)
    offs = (d[:, None] * Wp + d[None, :]).reshape(-1)  # (W2,)
    idx = (base.transpose(1, 2).contiguous()[..., None] + offs).reshape(B, M, -1)
    vals = torch.gather(sp.reshape(B, M, Hp * Wp), 2, idx)  # (B, M, K W2)
    out = vals.sum(1)
    return out.reshape(B, K, 2 * R + 1, 2 * R + 1)


def _parabola_offset(lm: Tensor, l0: Tensor, lp: Tensor) -> Tensor:
    """Vertex of the parabola through (-1, lm), (0, l0), (1, lp), clamped to [-0.5, 0.5]."""
    den = lm - 2.0 * l0 + lp
    off = 0.5 * (lm - lp) / torch.where(den.abs() > 1e-9, den, torch.full_like(den, -1e-9))
    return torch.nan_to_num(off, 0.0, 0.0, 0.0).clamp(-0.5, 0.5)


def _neighbour(vol: Tensor, k: Tensor, j: Tensor, i: Tensor, axis: int, d: int) -> Tensor:
    """Values of ``vol`` (B, K, W, W) at (k, j, i) moved by d along axis (edge-clamped)."""
    B, K, W, _ = vol.shape
    kk, jj, ii = k.clone(), j.clone(), i.clone()
    if axis == 0:
        kk = (kk + d).clamp(0, K - 1)
    elif axis == 1:
        jj = (jj + d).clamp(0, W - 1)
    else:
        ii = (ii + d).clamp(0, W - 1)
    flat = vol.reshape(B, -1)
    return torch.gather(flat, 1, (kk * W + jj) * W + ii)


def peaks(logits: Tensor, top_k: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Top-k local maxima of (B, K, W, W): indices (k, j, i) each (B, top_k) and logits
    (B, top_k), best first (-inf where fewer maxima exist)."""
    B, K, W, _ = logits.shape
    pooled = F.max_pool3d(logits[:, None], 3, stride=1, padding=1)[:, 0]
    is_max = logits >= pooled
    cand = torch.where(is_max, logits, torch.full_like(logits, -math.inf)).reshape(B, -1)
    n = min(int(top_k), cand.shape[-1])
    val, flat = cand.topk(n, dim=-1)
    k = flat // (W * W)
    j = (flat // W) % W
    i = flat % W
    return k, j, i, val


def pose_search(
    F_sat: Tensor,
    A_sat: Tensor,
    f_grd: Tensor,
    a_grd: Tensor,
    grd_valid: Tensor,
    points_level: Tensor,
    points_mask: Tensor,
    pose_prior: Tensor,
    proj: SatelliteProjection,
    sat_size_px: int,
    cfg: SearchConfig,
    tau: Tensor | float,
    window_m: Tensor | None = None,
) -> SearchResult:
    """Score every pose of the window around ``pose_prior`` on one feature level.

    ``F_sat`` (B, C, Hs, Ws) unit features of the whole ``sat_size_px`` crop and ``A_sat``
    (B, 1, Hs, Ws) attention; ``f_grd`` (B, N, C), ``a_grd`` (B, N), ``grd_valid`` (B, N) the
    points' ground features; ``points_level`` (B, N, 3) levelled IMU frame; ``pose_prior``
    (B, 3) east, north, yaw in the crop's local frame; ``tau`` the softmax temperature.
    ``window_m`` (B,) optional per-element half window (m, e.g. 3 sigma of a fused prior):
    lattice nodes outside it get logit -inf (the volume keeps the size of ``cfg.window_m``).
    """
    B, _, _, Ws = F_sat.shape
    dev = F_sat.device
    S = float(sat_size_px)
    stride = S / Ws  # crop px per feature px
    up = int(cfg.upsample)
    gamma = proj.gamma.to(dev, torch.float64)  # (B,)
    step = gamma * stride / up  # (B,) m
    max_window = float(cfg.window_m) if window_m is None else float(window_m.max())
    check_search_fits_crop(cfg, S, float(gamma.min()), max_window,
                           "sample.sat_size_px", "model.search.window_m")  # fmt: skip
    R = window_radius(max(max_window, 1e-6), float(step.min()))
    yaw_off = cfg.yaw_offsets_rad().to(dev)

    pts, f, w, ok = _gather_points(points_level, points_mask, f_grd, a_grd, grd_valid, cfg)
    n_pts = ok.sum(-1)
    prior_ok = torch.isfinite(pose_prior).all(-1)
    failed = (n_pts < int(cfg.min_points)) | ~prior_ok
    prior = torch.where(prior_ok[:, None], pose_prior, torch.zeros_like(pose_prior))

    # node (a, b) of the lattice is level pixel (a + 0.5) / up - 0.5; bilinear interpolation
    # is linear, so upsampling the (C-channel) map equals upsampling the (M-channel) similarity
    G_up = _upsample(F_sat * A_sat, up)
    sim_up = similarity(f, w, G_up)  # (B, M, Hl, Wl)
    nodes = _lattice_nodes(prior, pts, proj, yaw_off, stride, up)  # (B, K, M, 2)
    score = _window_scores(sim_up, nodes, ok, R)  # (B, K, W, W)
    wsum = w.sum(-1).clamp(min=1e-9).to(score.dtype)
    tau_t = torch.as_tensor(tau, dtype=score.dtype, device=dev)
    logits = score / wsum[:, None, None, None] / tau_t
    if window_m is not None:
        logits = _mask_outside(logits, R, step, window_m)
    log_prob = torch.log_softmax(logits.reshape(B, -1), -1).reshape(logits.shape)

    res = _summarise(logits.detach(), log_prob.detach(), prior, step, yaw_off, R, cfg)
    poses, peak_logits, peak_mass, ratio, cov = res
    poses = torch.where(failed[:, None, None], prior[:, None, :].to(poses.dtype), poses)
    return SearchResult(
        logits=logits,
        log_prob=log_prob,
        poses=poses.to(pose_prior.dtype),
        peak_logits=peak_logits,
        peak_mass=torch.where(failed, torch.zeros_like(peak_mass), peak_mass),
        mode_ratio=torch.where(failed, torch.ones_like(ratio), ratio),
        covariance=cov.to(pose_prior.dtype),
        failed=failed,
        n_points=n_pts,
        step_m=step.to(pose_prior.dtype),
        yaw_offsets=yaw_off,
        radius=R,
    )


def check_search_fits_crop(
    cfg: SearchConfig,
    sat_size_px: float,
    meters_per_pixel: float,
    window_m: float | None = None,
    size_key: str = "data.sample.sat_size_px",
    window_key: str = "model.search.window_m",
) -> None:
    """Raise :class:`ConfigError` naming ``size_key`` and ``window_key`` when the search window
    (``window_m``, default ``cfg.window_m``, half side in m) is wider than half the satellite
    crop (``sat_size_px`` px of ``meters_per_pixel`` m): the search would score poses whose
    points fall off the crop. Call it once the crop's metres per pixel are known (a dataset's
    first sample), before any work."""
    window = float(cfg.window_m if window_m is None else window_m)
    half_extent_m = float(meters_per_pixel) * float(sat_size_px) / 2.0
    if window > half_extent_m:
        raise ConfigError(
            f"{size_key}: the search window {window_key} (+-{window:.1f} m) is larger than "
            f"the satellite crop (+-{half_extent_m:.1f} m: {int(sat_size_px)} px x "
            f"{meters_per_pixel:.3f} m/px / 2): use a larger {size_key} or a smaller {window_key}"
        )


def _gather_points(
    points_level: Tensor,
    points_mask: Tensor,
    f_grd: Tensor,
    a_grd: Tensor,
    grd_valid: Tensor,
    cfg: SearchConfig,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(points (B, M, 3), features (B, M, C), weights (B, M), ok (B, M))`` of the
    ``cfg.n_points`` points the search scores: valid, finite, zeroed where not ``ok``."""
    C = f_grd.shape[-1]
    valid = grd_valid.bool() & points_mask.bool() & torch.isfinite(points_level).all(-1)
    valid = valid & torch.isfinite(a_grd)
    idx, ok = select_points(valid, cfg.n_points)
    pts = torch.gather(points_level, 1, idx[..., None].expand(-1, -1, 3))
    f = torch.gather(f_grd, 1, idx[..., None].expand(-1, -1, C))
    ok = ok & torch.isfinite(f).all(-1)
    w = torch.gather(a_grd, 1, idx) * ok.to(a_grd.dtype)
    f = torch.where(ok[..., None], f, torch.zeros_like(f))
    pts = torch.where(ok[..., None], pts, torch.zeros_like(pts))
    return pts, f, w, ok


def _lattice_nodes(
    prior: Tensor,
    pts: Tensor,
    proj: SatelliteProjection,
    yaw_off: Tensor,
    stride: float,
    up: int,
) -> Tensor:
    """(B, K, M, 2) nearest lattice node of every point under every yaw offset at zero
    shift from ``prior``."""
    K = yaw_off.numel()
    poses_k = prior.to(torch.float64)[:, None, :].repeat(1, K, 1)
    poses_k[..., 2] = poses_k[..., 2] + yaw_off
    pts64 = pts.to(torch.float64)
    uv = body_to_sat_uv(pts64[:, None].expand(-1, K, -1, -1), poses_k, _expand_proj(proj, K))
    uv_node = (uv + 0.5) / stride * up - 0.5  # crop px -> lattice node (pixel-centre both)
    return torch.round(uv_node).long()


def _mask_outside(logits: Tensor, R: int, step: Tensor, window_m: Tensor) -> Tensor:
    """``logits`` (B, K, W, W) with -inf at the nodes farther than ``window_m`` (B,) from the
    prior (Chebyshev distance, the window is a square)."""
    dev = logits.device
    d = torch.arange(-R, R + 1, device=dev, dtype=torch.float64)
    outside = (
        d.abs()[None, :, None].maximum(d.abs()[None, None, :]) * step[:, None, None]
        > window_m.to(dev, torch.float64)[:, None, None] + 1e-9
    )
    return logits.masked_fill(outside[:, None].to(dev), -math.inf)


def _expand_proj(proj: SatelliteProjection, K: int) -> SatelliteProjection:
    return SatelliteProjection(proj.data.to(torch.float64)[:, None].expand(-1, K, -1))


def node_pose(
    prior: Tensor, k: Tensor, j: Tensor, i: Tensor, step: Tensor, yaw_off: Tensor, R: int
) -> Tensor:
    """(B, n, 3) pose of lattice indices (float allowed) around ``prior`` (B, 3)."""
    p = prior.to(torch.float64)
    e = p[:, None, 0] + (i - R) * step[:, None]
    n = p[:, None, 1] - (j - R) * step[:, None]  # row j steps south
    K = yaw_off.numel()
    yaw_step = (yaw_off[1] - yaw_off[0]) if K > 1 else yaw_off.new_tensor(0.0)
    yaw = p[:, None, 2] + yaw_off[0] + k * yaw_step
    return torch.stack([e, n, yaw], -1)


def _summarise(
    logits: Tensor,
    log_prob: Tensor,
    prior: Tensor,
    step: Tensor,
    yaw_off: Tensor,
    R: int,
    cfg: SearchConfig,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    B, K, W, _ = logits.shape
    safe = torch.nan_to_num(logits, nan=-1e30, neginf=-1e30, posinf=1e30)
    k, j, i, val = peaks(safe, cfg.top_k)
    # sub-bin refinement of each maximum along each axis
    fk, fj, fi = (t.to(torch.float64) for t in (k, j, i))
    offs = []
    for axis in range(3):
        lm = _neighbour(safe, k, j, i, axis, -1).to(torch.float64)
        lp = _neighbour(safe, k, j, i, axis, +1).to(torch.float64)
        offs.append(_parabola_offset(lm, val.to(torch.float64), lp))
    poses = node_pose(prior, fk + offs[0], fj + offs[1], fi + offs[2], step, yaw_off, R)
    peak_logits = torch.where(val <= -1e29, torch.full_like(val, -math.inf), val)

    # probability mass and second moments around the best maximum
    prob = log_prob.exp()
    r = int(cfg.peak_radius)
    kk = torch.arange(K, device=logits.device)[None, :, None, None]
    jj = torch.arange(W, device=logits.device)[None, None, :, None]
    ii = torch.arange(W, device=logits.device)[None, None, None, :]
    k0, j0, i0 = (t[:, 0, None, None, None] for t in (k, j, i))
    near = ((kk - k0).abs() <= r) & ((jj - j0).abs() <= r) & ((ii - i0).abs() <= r)
    mass = (prob * near).sum((1, 2, 3))
    if val.shape[-1] > 1:
        ratio = torch.exp((peak_logits[:, 1] - peak_logits[:, 0]).clamp(max=0.0))
        ratio = torch.nan_to_num(ratio, nan=0.0)
    else:
        ratio = torch.zeros_like(mass)
    wide = ((kk - k0).abs() <= 3) & ((jj - j0).abs() <= 3) & ((ii - i0).abs() <= 3)
    pw = (prob * wide).to(torch.float64)
    pw = pw / pw.sum((1, 2, 3), keepdim=True).clamp(min=1e-30)
    yaw_step = float(yaw_off[1] - yaw_off[0]) if K > 1 else 0.0
    de = ((ii - i0) * step[:, None, None, None]).to(torch.float64).expand_as(pw)
    dn = (-(jj - j0) * step[:, None, None, None]).to(torch.float64).expand_as(pw)
    dy = ((kk - k0).to(torch.float64) * yaw_step).expand_as(pw)
    D = torch.stack([de, dn, dy], -1)  # (B, K, W, W, 3)
    mean = (pw[..., None] * D).sum((1, 2, 3))
    Dc = D - mean[:, None, None, None, :]
    cov = torch.einsum("bkji,bkjix,bkjiy->bxy", pw, Dc, Dc)
    # quantisation of the lattice: a uniform cell adds step^2 / 12 per axis
    q = torch.stack([step**2 / 12.0, step**2 / 12.0, torch.full_like(step, yaw_step**2 / 12.0)], -1)
    cov = cov + torch.diag_embed(q.to(torch.float64))
    return poses, peak_logits, mass, ratio, cov


def truth_nll(res: SearchResult, pose_prior: Tensor, pose_gt: Tensor) -> tuple[Tensor, Tensor]:
    """Negative log-likelihood ``(B,)`` of the true pose under the search volume (trilinear
    interpolation of the probability between the 8 surrounding nodes) and whether the truth
    lies inside the volume ``(B,)`` (the NLL is 0 where it does not, or where ``failed``)."""
    B, K, W, _ = res.log_prob.shape
    R = res.radius
    d = (pose_gt - pose_prior).to(torch.float64)
    yaw_off = res.yaw_offsets.to(d.device)
    yaw_step = float(yaw_off[1] - yaw_off[0]) if K > 1 else 1.0
    step = res.step_m.to(torch.float64)
    ci = d[:, 0] / step + R
    cj = -d[:, 1] / step + R
    dyaw = torch.atan2(torch.sin(d[:, 2]), torch.cos(d[:, 2]))
    ck = (dyaw - float(yaw_off[0])) / yaw_step if K > 1 else torch.zeros_like(dyaw)
    inside = (ci >= 0) & (ci <= W - 1) & (cj >= 0) & (cj <= W - 1) & (ck >= 0) & (ck <= K - 1)
    inside = inside & ~res.failed
    prob = res.log_prob.exp().reshape(B, -1)
    c = torch.stack([ck, cj, ci], -1).clamp(min=0.0)
    hi = torch.tensor([K - 1, W - 1, W - 1], dtype=c.dtype, device=c.device)
    c = torch.minimum(c, hi)
    lo = torch.minimum(c.floor(), (hi - 1).clamp(min=0))
    t = c - lo
    lo = lo.long()
    p = torch.zeros(B, dtype=prob.dtype, device=prob.device)
    for dk in (0, 1):
        for dj in (0, 1):
            for di in (0, 1):
                kk = (lo[:, 0] + dk).clamp(max=K - 1)
                jj = (lo[:, 1] + dj).clamp(max=W - 1)
                ii = (lo[:, 2] + di).clamp(max=W - 1)
                wgt = (t[:, 0] if dk else 1 - t[:, 0]) * (t[:, 1] if dj else 1 - t[:, 1])
                wgt = wgt * (t[:, 2] if di else 1 - t[:, 2])
                val = torch.gather(prob, 1, ((kk * W + jj) * W + ii)[:, None])[:, 0]
                p = p + wgt.to(prob.dtype) * val
    nll = -torch.log(p.clamp(min=1e-12))
    return torch.where(inside, nll, torch.zeros_like(nll)), inside


__all__ = [
    "MAX_POINTS",
    "MAX_TOP_K",
    "MAX_UPSAMPLE",
    "MAX_WINDOW_M",
    "SearchConfig",
    "SearchResult",
    "check_search_fits_crop",
    "lattice_step_m",
    "node_pose",
    "peaks",
    "pose_search",
    "select_points",
    "similarity",
    "truth_nll",
    "window_radius",
]

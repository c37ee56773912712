"""The fast path of the LM solver: one level's Gauss-Newton system, cached per point.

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

import numpy as np
import torch
from torch import Tensor

from sibcl_fg.geometry.satellite import SatelliteProjection

from .residuals import LevelInput
from .robust import RobustCost, get_robust_cost, get_robust_weight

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
        pdata = self._init_ground(level, mask, proj)
        self._init_satellite(level)
        self._init_geometry(points, pdata, sat_size_px)
        self._init_cache(workspace)

    def _init_ground(self, level: LevelInput, mask: Tensor, proj: SatelliteProjection) -> Tensor:
        """The ground side, sanitised: a non-finite usable value fails its element
        (``bad_input``). Returns the (B, 5) projection data (identity where bad)."""
        B, N, C = self.B, self.N, self.C
        dt, dev = self.one.dtype, self.one.device
        kw = {"dtype": dt, "device": dev}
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
        return pdata

    def _init_satellite(self, level: LevelInput) -> None:
        """The satellite side: one row of C features per pixel, a view (contiguous rows for a
        channels-last map; strided rows, slower gathers, for NCHW: copying is slower still)."""
        B, C, Hs, Ws = self.B, self.C, self.H, self.W
        dt = self.one.dtype
        self.F_rows = level.F_sat.to(dt).permute(0, 2, 3, 1).reshape(B * Hs * Ws, C)
        A = level.A_sat.to(dt).reshape(B, Hs, Ws)
        self.A_flat = A.reshape(B * Hs * Ws)
        self.offs4 = torch.tensor([0, 1, Ws, Ws + 1], device=self.one.device)

    def _init_geometry(self, points: Tensor, pdata: Tensor, sat_size_px: int) -> None:
        """(u, v, a, b, 1) = K(pose) (px, py, 1) with K linear in z = (cos, sin, e, n, 1), the
        points' planar coordinates and the assembly scaled to metres."""
        B, Hs, Ws = self.B, self.H, self.W
        dt, dev = self.one.dtype, self.one.device
        kw = {"dtype": dt, "device": dev}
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

    def _init_cache(self, workspace: dict | None) -> None:
        """Cell ids, the cached coefficients and the gather workspace."""
        B, N, Hs, Ws = self.B, self.N, self.H, self.W
        dt, dev = self.one.dtype, self.one.device
        kw = {"dtype": dt, "device": dev}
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


__all__ = ["LevelEval", "LevelSystem"]

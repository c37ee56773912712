"""Satellite-image geometry of the paper (SIBCL, ICRA 2023, eqs. 1, 2 and the chain of eq. 7).

Frames:

* ``enu``: x east, y north, z up (the KITTI devkit's scaled-Mercator metres, see ``geodesy``).
* satellite metric frame (paper): x east, y south, z down, i.e. ``p_sat = R_enu2sat p_enu``
  with ``R_enu2sat = diag(1, -1, -1)`` (a 180 deg rotation about east), both frames sharing an
  origin (normally the patch centre).
* satellite pixels: a north-up patch, ``u`` right (east), ``v`` down (south); orthographic,
  ``u = x / gamma + c_u``, ``v = y / gamma + c_v`` (eq. 1), gamma in metres per pixel (eq. 2).

Pixel convention (shared with the camera wrappers): the *centre* of pixel ``(0, 0)`` is at
``uv = (0, 0)``, so an image of width ``W`` spans ``u`` in ``[-0.5, W - 0.5]`` and its centre is
``(W - 1) / 2``. This is the convention of ``grid_sample(..., align_corners=True)`` after
``2 uv / (size - 1) - 1``. A patch centred on a position (as the static-map APIs cut them) has
that position at ``c = (size - 1) / 2``.

Functions take numpy arrays or torch tensors (leading dims are the batch) and return numpy for
numpy input, torch otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeAlias

import numpy as np
import torch

from .geodesy import meters_per_pixel
from .wrapper import TensorWrapper

Array: TypeAlias = np.ndarray | torch.Tensor

R_ENU2SAT = np.diag([1.0, -1.0, -1.0])
"""Rotation ENU (x east, y north, z up) -> satellite metric frame (x east, y south, z down)."""
T_ENU2SAT = np.diag([1.0, -1.0, -1.0, 1.0])
"""The same as a 4x4 rigid transform (no translation: both frames share their origin)."""
R_ENU2SAT.setflags(write=False)
T_ENU2SAT.setflags(write=False)


def _as_tensors(*xs: Any) -> tuple[list[torch.Tensor], bool]:
    """Convert to tensors of one promoted floating dtype; flag whether any input was numpy."""
    was_numpy = any(isinstance(x, np.ndarray) for x in xs)
    ts = [torch.as_tensor(x) for x in xs]
    dtype = torch.float64 if was_numpy else torch.get_default_dtype()
    floats = [t.dtype for t in ts if t.is_floating_point()]
    if floats:
        dtype = floats[0]
        for d in floats[1:]:
            dtype = torch.promote_types(dtype, d)
    device = next((x.device for x in xs if isinstance(x, torch.Tensor)), torch.device("cpu"))
    return [t.to(device=device, dtype=dtype) for t in ts], was_numpy


def _back(x: torch.Tensor, to_numpy: bool) -> Array:
    return x.detach().cpu().numpy() if to_numpy else x


def _flip_yz(p: Array) -> Array:
    """Apply diag(1, -1[, -1]) to the last dim (2 or 3 components)."""
    k = p.shape[-1]
    if k not in (2, 3):
        raise ValueError(f"expected (..., 2) or (..., 3) coordinates, got {tuple(p.shape)}")
    sign = [1.0, -1.0, -1.0][:k]
    if isinstance(p, torch.Tensor):
        return p * torch.tensor(sign, dtype=p.dtype, device=p.device)
    return np.asarray(p, dtype=np.float64) * np.asarray(sign)


def enu_to_sat_xy(xy_enu: Array) -> Array:
    """ENU (east, north) -> satellite metric (east, south); ``(..., 3)`` also flips z (up->down)."""
    return _flip_yz(xy_enu)


def sat_to_enu_xy(xy_sat: Array) -> Array:
    """Satellite metric (east, south) -> ENU (east, north); the flip is its own inverse."""
    return _flip_yz(xy_sat)


def yaw_to_sat(yaw_enu: Array | float) -> Array | float:
    """Heading in ENU (0 = east, counter-clockwise seen from above) -> satellite frame.

    The satellite frame's z points down, so a rotation about it that is counter-clockwise seen
    from below is clockwise seen from above: ``R_enu2sat Rz(a) R_enu2sat^T = Rz(-a)``, the sign
    flips. Equivalently, in pixels (v down) the heading grows clockwise.
    """
    return -yaw_enu


yaw_from_sat = yaw_to_sat  # the sign flip is an involution


class SatelliteProjection(TensorWrapper):
    """Batched orthographic satellite projection (paper eq. 1), like a camera wrapper.

    ``data`` is a tensor ``(..., 5)``: ``(width, height, gamma, c_u, c_v)`` with the patch size
    in pixels, ``gamma`` the metres per pixel and ``(c_u, c_v)`` the pixel of the metric origin.
    Leading dims are the batch; points passed to the methods are ``(..., N, k)``.
    """

    param_dim = 5

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_gamma(
        cls,
        gamma: Array | float,
        size_px: int | Sequence[int] | Array,
        center: Array | Sequence[float] | None = None,
    ) -> SatelliteProjection:
        """From metres per pixel and a size ``W``, ``(W, H)`` or ``(..., 2)``.

        The centre defaults to ``(size - 1) / 2``. A float or numpy ``gamma`` gives float64
        data (not torch's float32 default); a tensor keeps its floating dtype. A size whose
        last dim is 2 is read as ``(W, H)``; any other shape as square sizes per batch element.
        """
        if isinstance(gamma, torch.Tensor):
            g = gamma if gamma.is_floating_point() else gamma.to(torch.get_default_dtype())
        else:
            g = torch.as_tensor(np.asarray(gamma, dtype=np.float64))
        size = torch.as_tensor(size_px, dtype=g.dtype, device=g.device)
        if size.ndim == 0 or size.shape[-1] != 2:
            size = size[..., None].expand(*size.shape, 2)
        c = (size - 1) / 2 if center is None else torch.as_tensor(center, dtype=g.dtype)
        g, size, c = torch.broadcast_tensors(g[..., None], size, c.to(g.device))
        return cls(torch.cat([size, g[..., :1], c], dim=-1))

    @classmethod
    def from_patch(
        cls,
        lat_deg: Array | float,
        size_px: int | Sequence[int] | Array,
        zoom: float = 18,
        scale: float = 2,
    ) -> SatelliteProjection:
        """A north-up patch of ``size_px`` centred on latitude ``lat_deg`` (batch: ``lat``'s dims).

        ``gamma = meters_per_pixel(lat, zoom, scale)`` and the centre is ``(size - 1) / 2``. A
        float or numpy latitude gives float64 data.
        """
        gamma = meters_per_pixel(lat_deg, zoom, scale)
        return cls.from_gamma(gamma, size_px)

    # ----------------------------------------------------------------- accessors
    @property
    def size(self) -> torch.Tensor:
        """``(..., 2)`` width, height in pixels."""
        return self.data[..., 0:2]

    @property
    def gamma(self) -> torch.Tensor:
        """``(...)`` metres per pixel."""
        return self.data[..., 2]

    @property
    def c(self) -> torch.Tensor:
        """``(..., 2)`` pixel of the metric origin."""
        return self.data[..., 3:5]

    # ----------------------------------------------------------------- geometry
    def _prep(self, *xs: Any) -> tuple[list[torch.Tensor], bool]:
        ts, was_numpy = _as_tensors(self.data, *xs)
        return ts, was_numpy

    def project(self, xy_sat: Array) -> Array:
        """Satellite metric points ``(..., N, 2|3)`` (z ignored) -> pixels ``(..., N, 2)``."""
        (d, p), np_out = self._prep(xy_sat)
        uv = p[..., :2] / d[..., None, 2:3] + d[..., None, 3:5]
        return _back(uv, np_out)

    def unproject(self, uv: Array) -> Array:
        """Pixels ``(..., N, 2)`` -> satellite metric ``(x, y)`` ``(..., N, 2)`` (z unknown)."""
        (d, q), np_out = self._prep(uv)
        return _back((q - d[..., None, 3:5]) * d[..., None, 2:3], np_out)

    def J_uv_xy(self) -> torch.Tensor:
        """``d uv / d (x, y)`` of :meth:`project`: ``(..., 2, 2) = diag(1 / gamma)``."""
        inv = 1.0 / self.gamma
        J = torch.zeros(*self.shape, 2, 2, dtype=self.dtype, device=self.device)
        J[..., 0, 0] = inv
        J[..., 1, 1] = inv
        return J

    def valid(self, uv: Array, margin: float = 0.0) -> Array:
        """``(..., N)`` bool: ``uv`` within ``[margin, size - 1 - margin]``.

        With the default margin these are the points whose bilinear neighbours all lie inside
        the patch (pixel centres span ``0 .. size - 1``).
        """
        (d, q), np_out = self._prep(uv)
        size = d[..., None, 0:2]
        ok = ((q >= margin) & (q <= size - 1 - margin)).all(dim=-1)
        return _back(ok, np_out)

    def crop(
        self, left_top: Array | Sequence[float], size: Array | Sequence[float]
    ) -> SatelliteProjection:
        """The projection of the crop ``[left_top, left_top + size)`` of the patch (pixels)."""
        (d, lt, sz), _ = _as_tensors(self.data, left_top, size)
        lt, sz = lt.expand(*d.shape[:-1], 2), sz.expand(*d.shape[:-1], 2)
        return self.__class__(torch.cat([sz, d[..., 2:3], d[..., 3:5] - lt], dim=-1))

    def scale(self, factor: Array | float) -> SatelliteProjection:
        """The projection after resizing the patch by ``factor`` (isotropic, ``(...)`` or scalar).

        With pixel centres at integers, a resize maps ``u -> (u + 0.5) s - 0.5``; the size grows
        by ``s`` and the metres per pixel shrink by ``s``.
        """
        (d, s), _ = _as_tensors(self.data, factor)
        s = s[..., None]
        size = d[..., 0:2] * s
        c = (d[..., 3:5] + 0.5) * s - 0.5
        gamma = d[..., 2:3] / s
        size, gamma, c = torch.broadcast_tensors(size, gamma, c)
        return self.__class__(torch.cat([size, gamma[..., :1], c], dim=-1))


# --------------------------------------------------------------------------- 3-DoF pose chain
def _rotate_xy(points: torch.Tensor, yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    cy, sy = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    x, y = points[..., 0], points[..., 1]
    return cy * x - sy * y, sy * x + cy * y


def body_to_sat_uv(points_body: Array, pose: Array, proj: SatelliteProjection) -> Array:
    """Satellite pixels of body-frame points under a 3-DoF ENU pose.

    ``points_body`` ``(..., N, 2|3)`` in the vehicle frame (x forward, y left; z ignored by the
    orthographic projection), ``pose`` ``(..., 3) = (east, north, yaw)`` in the patch's ENU
    frame (origin at the projection's ``c``). ``uv = proj(enu_to_sat(R(yaw) p_xy + t))``.
    """
    (d, p, q), np_out = _as_tensors(proj.data, points_body, pose)
    rx, ry = _rotate_xy(p, q[..., 2])
    x_sat = rx + q[..., None, 0]
    y_sat = -(ry + q[..., None, 1])  # north -> south
    gamma = d[..., None, 2]
    uv = torch.stack([x_sat / gamma + d[..., None, 3], y_sat / gamma + d[..., None, 4]], dim=-1)
    return _back(uv, np_out)


def J_uv_pose(points_body: Array, pose: Array, proj: SatelliteProjection) -> Array:
    """Jacobian of :func:`body_to_sat_uv` w.r.t. ``(east, north, yaw)``: ``(..., N, 2, 3)``.

    The chain of the paper's eq. 7 without the feature gradient:
    ``d uv / d xy_sat`` (= diag(1/gamma)) ``@ d xy_sat / d xy_enu`` (= diag(1, -1))
    ``@ d xy_enu / d pose`` (= [[1, 0, -(Rp)_y], [0, 1, (Rp)_x]]), multiplied out per entry.
    """
    (d, p, q), np_out = _as_tensors(proj.data, points_body, pose)
    rx, ry = _rotate_xy(p, q[..., 2])
    inv = (1.0 / d[..., None, 2]).expand_as(rx)
    zero = torch.zeros_like(inv)
    row_u = torch.stack([inv, zero, -ry * inv], dim=-1)
    row_v = torch.stack([zero, -inv, -rx * inv], dim=-1)
    return _back(torch.stack([row_u, row_v], dim=-2), np_out)


def sat_patch_extent_m(proj: SatelliteProjection) -> torch.Tensor:
    """``(..., 2)`` ground width and height of the patch in metres (``size * gamma``)."""
    return proj.size * proj.gamma[..., None]


__all__ = [
    "R_ENU2SAT",
    "T_ENU2SAT",
    "SatelliteProjection",
    "J_uv_pose",
    "body_to_sat_uv",
    "enu_to_sat_xy",
    "sat_patch_extent_m",
    "sat_to_enu_xy",
    "yaw_from_sat",
    "yaw_to_sat",
]

"""Geodesy: Web Mercator pixels and tiles, the KITTI devkit's scaled-Mercator frame, OXTS poses.

Two metric conventions meet here:

* Web Mercator pixels (satellite tiles): at zoom ``z`` and tile scale ``s`` (2 for high-DPI
  tiles) the world is ``256 * 2**z * s`` pixels wide, ``x`` grows east and ``y`` grows south with
  ``y = 0`` at the north edge (lat ~85.05 deg). The pixel coordinates returned here are
  continuous: integer pixel ``i`` covers ``[i, i + 1)``; XYZ tile ``(x, y)`` covers pixels
  ``[256 x, 256 (x + 1))`` at scale 1 (``256 s`` pixels at scale ``s``, same tile index).
* The local metric frame of the KITTI devkit (``enu``: x east, y north, z up): spherical
  Mercator metres multiplied by ``scale = cos(lat0)`` of a reference latitude, translated so
  that a chosen origin is at zero. Near ``lat0`` these are true metres on the ground.

Both are the same Mercator projection up to a scale and an offset, so the map between local ENU
metres and global pixels is exactly affine: ``px = px0 + x / gamma0`` and
``py = py0 - y / gamma0`` with ``gamma0 = meters_per_pixel(lat0, zoom, scale)``. That is why the
satellite image is an orthographic (linear) projection in this frame (paper, eq. 1).

Every function accepts numpy arrays, torch tensors or Python floats (leading dims are the
batch, broadcast together) and returns the library type of its inputs (numpy for floats).
Computations run in float64; torch results are cast back to the inputs' floating dtype.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
import torch

Array: TypeAlias = np.ndarray | torch.Tensor
ArrayLike: TypeAlias = np.ndarray | torch.Tensor | float

EARTH_RADIUS_M = 6378137.0
"""WGS84 equatorial radius, the sphere radius of (Web) Mercator."""
MPP_EQUATOR_ZOOM0 = 156543.03392
"""Metres per pixel at the equator, zoom 0, scale 1 (paper eq. 2; = 2 pi R / 256 rounded)."""
TILE_SIZE = 256
"""Pixels per tile side at scale 1."""

# The exact value behind MPP_EQUATOR_ZOOM0 (they differ by 5e-11 relative). The affine
# ENU <-> pixel map uses it so that to_pixel agrees with latlon_to_pixel to float64 precision.
_MPP_EXACT = 2.0 * math.pi * EARTH_RADIUS_M / TILE_SIZE

OXTS_FIELDS: tuple[str, ...] = (
    "lat", "lon", "alt", "roll", "pitch", "yaw",
    "vn", "ve", "vf", "vl", "vu",
    "ax", "ay", "az", "af", "al", "au",
    "wx", "wy", "wz", "wf", "wl", "wu",
    "pos_accuracy", "vel_accuracy", "navstat", "numsats", "posmode", "velmode", "orimode",
)  # fmt: skip
"""The 30 fields of a KITTI OXTS packet, in ``dataformat.txt`` order (its third ``ay`` is a
typo of the devkit for ``az``)."""


# --------------------------------------------------------------------------- backend helpers
def _prep(*xs: Any) -> tuple[Any, list[Any], torch.dtype | None]:
    """Return (namespace, inputs as float64 arrays of that namespace, torch output dtype)."""
    tensors = [x for x in xs if isinstance(x, torch.Tensor)]
    if not tensors:
        return np, [np.asarray(x, dtype=np.float64) for x in xs], None
    device = tensors[0].device
    floats = [t.dtype for t in tensors if t.is_floating_point()]
    out_dtype = floats[0] if floats else torch.float64
    for d in floats[1:]:
        out_dtype = torch.promote_types(out_dtype, d)
    conv = [torch.as_tensor(x, dtype=torch.float64, device=device) for x in xs]
    return torch, conv, out_dtype


def _out(x: Any, dtype: torch.dtype | None) -> Any:
    return x if dtype is None else x.to(dtype)


def _stack(xp: Any, xs: list[Any]) -> Any:
    if xp is torch:
        return torch.stack(torch.broadcast_tensors(*xs), dim=-1)
    return np.stack(np.broadcast_arrays(*xs), axis=-1)


def _world_px(zoom: float, scale: float) -> float:
    return float(TILE_SIZE * 2.0**zoom * scale)


# --------------------------------------------------------------------------- Web Mercator
def meters_per_pixel(lat_deg: ArrayLike, zoom: float = 18, scale: float = 2) -> Array:
    """Ground metres per satellite pixel at a latitude (paper eq. 2).

    ``gamma = 156543.03392 * cos(lat) / (2**zoom * scale)``; 0.19583 m at 49.015 deg, zoom 18,
    scale 2.
    """
    xp, (lat,), dt = _prep(lat_deg)
    return _out(MPP_EQUATOR_ZOOM0 * xp.cos(xp.deg2rad(lat)) / (2.0**zoom * scale), dt)


def latlon_to_pixel(
    lat_deg: ArrayLike, lon_deg: ArrayLike, zoom: float, scale: float = 1
) -> tuple[Array, Array]:
    """Global Web Mercator pixel coordinates ``(px, py)`` of WGS84 lat/lon (degrees).

    The world is ``256 * 2**zoom * scale`` pixels wide; ``py = 0`` at the north edge.
    """
    xp, (lat, lon), dt = _prep(lat_deg, lon_deg)
    w = _world_px(zoom, scale)
    px = (lon + 180.0) / 360.0 * w
    # asinh(tan(lat)) == ln(tan(pi/4 + lat/2)), without the cancellation near the equator.
    py = (0.5 - xp.arcsinh(xp.tan(xp.deg2rad(lat))) / (2.0 * math.pi)) * w
    return _out(px, dt), _out(py, dt)


def pixel_to_latlon(
    px: ArrayLike, py: ArrayLike, zoom: float, scale: float = 1
) -> tuple[Array, Array]:
    """Inverse of :func:`latlon_to_pixel`: global pixels -> ``(lat_deg, lon_deg)``."""
    xp, (px_, py_), dt = _prep(px, py)
    w = _world_px(zoom, scale)
    lon = px_ / w * 360.0 - 180.0
    lat = xp.rad2deg(xp.arctan(xp.sinh(math.pi * (1.0 - 2.0 * py_ / w))))
    return _out(lat, dt), _out(lon, dt)


def latlon_to_tile(lat_deg: ArrayLike, lon_deg: ArrayLike, zoom: int) -> tuple[Array, Array]:
    """Integer XYZ (slippy-map) tile indices ``(x, y)`` containing a lat/lon.

    The index does not depend on the tile scale (a high-DPI tile has the same footprint).
    Coordinates on the world's east/south edge are clamped into the last tile.
    """
    px, py = latlon_to_pixel(lat_deg, lon_deg, zoom, 1)
    n = 2**zoom
    if isinstance(px, torch.Tensor):
        px, py = px.double(), py.double()
        tx = torch.floor(px / TILE_SIZE).long().clamp(0, n - 1)
        ty = torch.floor(py / TILE_SIZE).long().clamp(0, n - 1)
        return tx, ty
    tx = np.clip(np.floor(px / TILE_SIZE).astype(np.int64), 0, n - 1)
    ty = np.clip(np.floor(py / TILE_SIZE).astype(np.int64), 0, n - 1)
    return tx, ty


def tile_bounds(x: ArrayLike, y: ArrayLike, zoom: int) -> tuple[Array, Array, Array, Array]:
    """Footprint of XYZ tile ``(x, y)``: ``(lat_north, lon_west, lat_south, lon_east)``."""
    xp, (x_, y_), dt = _prep(x, y)
    lat_n, lon_w = pixel_to_latlon(x_ * TILE_SIZE, y_ * TILE_SIZE, zoom, 1)
    lat_s, lon_e = pixel_to_latlon((x_ + 1) * TILE_SIZE, (y_ + 1) * TILE_SIZE, zoom, 1)
    return _out(lat_n, dt), _out(lon_w, dt), _out(lat_s, dt), _out(lon_e, dt)


# --------------------------------------------------------------------------- scaled Mercator
def mercator_scale(lat0_deg: ArrayLike) -> Array:
    """The KITTI devkit's Mercator scale ``cos(lat0)`` of a reference latitude."""
    xp, (lat,), dt = _prep(lat0_deg)
    return _out(xp.cos(xp.deg2rad(lat)), dt)


def latlon_to_mercator(
    lat_deg: ArrayLike, lon_deg: ArrayLike, scale: ArrayLike
) -> tuple[Array, Array]:
    """Scaled Mercator metres ``(mx, my)`` exactly as the KITTI devkit (``latToMercator``).

    ``mx = scale * lon * pi * R / 180``, ``my = scale * R * ln(tan((90 + lat) * pi / 360))``.
    """
    xp, (lat, lon, s), dt = _prep(lat_deg, lon_deg, scale)
    mx = s * lon * math.pi * EARTH_RADIUS_M / 180.0
    my = s * EARTH_RADIUS_M * xp.log(xp.tan((90.0 + lat) * math.pi / 360.0))
    return _out(mx, dt), _out(my, dt)


def mercator_to_latlon(mx: ArrayLike, my: ArrayLike, scale: ArrayLike) -> tuple[Array, Array]:
    """Inverse of :func:`latlon_to_mercator`: ``(mx, my)`` metres -> ``(lat_deg, lon_deg)``."""
    xp, (mx_, my_, s), dt = _prep(mx, my, scale)
    lon = mx_ * 180.0 / (math.pi * EARTH_RADIUS_M * s)
    lat = 360.0 / math.pi * xp.arctan(xp.exp(my_ / (EARTH_RADIUS_M * s))) - 90.0
    return _out(lat, dt), _out(lon, dt)


@dataclass(frozen=True)
class LocalFrame:
    """A local ENU frame (x east, y north, z up, metres) in the KITTI devkit's scaled Mercator.

    ``to_local`` gives ``(mx - mx0, my - my0, alt - alt0)`` where ``(mx0, my0)`` is the origin's
    Mercator position at the frame's ``scale`` (``cos(lat0)`` unless given).
    """

    lat0: float
    lon0: float
    alt0: float = 0.0
    scale: float | None = None  # None -> cos(lat0), the devkit's choice

    def __post_init__(self) -> None:
        # Plain floats: the origin is a constant, and float64 keeps mm precision at 1e7 m.
        object.__setattr__(self, "lat0", float(self.lat0))
        object.__setattr__(self, "lon0", float(self.lon0))
        object.__setattr__(self, "alt0", float(self.alt0))
        s = math.cos(math.radians(self.lat0)) if self.scale is None else float(self.scale)
        object.__setattr__(self, "scale", s)

    @classmethod
    def from_oxts(cls, oxts: Array) -> LocalFrame:
        """The devkit's default frame: origin and scale from the first packet of a log."""
        arr = oxts.detach().cpu().numpy() if isinstance(oxts, torch.Tensor) else oxts
        arr = np.asarray(arr, dtype=np.float64)
        first = arr.reshape(-1, arr.shape[-1])[0]
        return cls(float(first[0]), float(first[1]), float(first[2]))

    @property
    def _s(self) -> float:
        assert self.scale is not None  # set by __post_init__
        return self.scale

    @property
    def origin_mercator(self) -> tuple[float, float]:
        """``(mx0, my0)``: the origin in scaled Mercator metres."""
        mx0 = self._s * self.lon0 * math.pi * EARTH_RADIUS_M / 180.0
        my0 = self._s * EARTH_RADIUS_M * math.log(math.tan((90.0 + self.lat0) * math.pi / 360.0))
        return mx0, my0

    def to_local(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt: ArrayLike | None = None
    ) -> Array:
        """WGS84 lat/lon (deg) and altitude (m; ``alt0`` if None) -> ENU metres ``(..., 3)``."""
        alt = self.alt0 if alt is None else alt
        xp, (lat, lon, a), dt = _prep(lat_deg, lon_deg, alt)
        mx, my = latlon_to_mercator(lat, lon, self._s)
        mx0, my0 = self.origin_mercator
        return _out(_stack(xp, [mx - mx0, my - my0, a - self.alt0]), dt)

    def to_latlon(self, xyz: Array) -> tuple[Array, Array, Array]:
        """ENU metres ``(..., 3)`` (or ``(..., 2)``: altitude ``alt0``) -> ``(lat, lon, alt)``."""
        xp, (p,), dt = _prep(xyz)
        mx0, my0 = self.origin_mercator
        lat, lon = mercator_to_latlon(p[..., 0] + mx0, p[..., 1] + my0, self._s)
        alt = p[..., 2] + self.alt0 if p.shape[-1] > 2 else p[..., 0] * 0.0 + self.alt0
        return _out(lat, dt), _out(lon, dt), _out(alt, dt)

    def pixel_gamma(self, zoom: float, scale: float = 1) -> float:
        """Metres per pixel of the affine ENU <-> pixel map (the slope of :meth:`to_pixel`).

        Equals ``meters_per_pixel(lat0, zoom, scale)`` when the frame's scale is ``cos(lat0)``
        (up to the 5e-11 rounding of the paper's constant).
        """
        return _MPP_EXACT * self._s / (2.0**zoom * scale)

    def _pixel_origin(self, zoom: float, scale: float) -> tuple[float, float, float]:
        w = _world_px(zoom, scale)
        k = 1.0 / self.pixel_gamma(zoom, scale)
        mx0, my0 = self.origin_mercator
        return 0.5 * w + mx0 * k, 0.5 * w - my0 * k, k

    def to_pixel(self, xy: Array, zoom: float, scale: float = 1) -> tuple[Array, Array]:
        """ENU metres ``(..., 2|3)`` (z ignored) -> global Web Mercator pixels ``(px, py)``.

        Exactly affine: ``px = px0 + x / gamma0``, ``py = py0 - y / gamma0`` (``y`` north,
        ``py`` south), with ``(px0, py0)`` the origin's pixel and ``gamma0`` the
        :meth:`pixel_gamma` at ``zoom`` and tile ``scale``.
        """
        _, (p,), dt = _prep(xy)
        px0, py0, k = self._pixel_origin(zoom, scale)
        return _out(px0 + p[..., 0] * k, dt), _out(py0 - p[..., 1] * k, dt)

    def from_pixel(self, px: ArrayLike, py: ArrayLike, zoom: float, scale: float = 1) -> Array:
        """Inverse of :meth:`to_pixel`: global pixels -> ENU ``(..., 2)`` metres."""
        xp, (px_, py_), dt = _prep(px, py)
        px0, py0, k = self._pixel_origin(zoom, scale)
        return _out(_stack(xp, [(px_ - px0) / k, (py0 - py_) / k]), dt)


# --------------------------------------------------------------------------- OXTS
def _rpy_to_matrix(xp: Any, roll: Any, pitch: Any, yaw: Any) -> Any:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` as ``(..., 3, 3)``."""
    cr, sr = xp.cos(roll), xp.sin(roll)
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    rows = [
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ]  # fmt: skip
    m = _stack(xp, rows)
    return m.reshape(*m.shape[:-1], 3, 3)


def _homogeneous(xp: Any, R: Any, t: Any) -> Any:
    batch = tuple(R.shape[:-2])
    if xp is torch:
        T = torch.zeros(*batch, 4, 4, dtype=R.dtype, device=R.device)
    else:
        T = np.zeros((*batch, 4, 4), dtype=R.dtype)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def oxts_to_poses(
    oxts: Array, frame: LocalFrame | None = None, relative_to_first: bool = False
) -> Array:
    """OXTS packets ``(..., 30)`` -> poses ``T_imu2enu`` ``(..., 4, 4)`` float64.

    Follows the KITTI devkit: ``t = (mx, my, alt)`` in scaled Mercator minus the frame origin,
    ``R = Rz(yaw) Ry(pitch) Rx(roll)``. Only the first six fields are read. Without ``frame``
    the origin and scale come from the first packet (``LocalFrame.from_oxts``), so the first
    pose has zero translation but keeps its rotation (as pykitti does). The MATLAB devkit's
    ``convertOxtsToPose`` additionally left-multiplies every pose by the inverse of the first
    one; ``relative_to_first=True`` does exactly that (the first pose is then the identity, and
    the result is no longer expressed in ``enu``). Returns numpy float64 for numpy input and a
    float64 tensor for a tensor.
    """
    if oxts.shape[-1] < 6:
        raise ValueError(f"OXTS packets need at least 6 fields, got shape {tuple(oxts.shape)}")
    if frame is None:
        frame = LocalFrame.from_oxts(oxts)
    xp, (o,), _ = _prep(oxts)
    t = frame.to_local(o[..., 0], o[..., 1], o[..., 2])
    T = _homogeneous(xp, _rpy_to_matrix(xp, o[..., 3], o[..., 4], o[..., 5]), t)
    if relative_to_first:
        T0 = T.reshape(-1, 4, 4)[0]
        R0t = T0[:3, :3].T
        T0_inv = _homogeneous(xp, R0t, -(R0t @ T0[:3, 3]))
        T = T0_inv @ T
    return T


def poses_to_oxts_latlon(
    T_imu2enu: Array, frame: LocalFrame
) -> tuple[Array, Array, Array, Array, Array, Array]:
    """Inverse of :func:`oxts_to_poses` (not with ``relative_to_first``).

    ``(..., 4, 4)`` poses in ``frame`` -> ``(lat_deg, lon_deg, alt, roll, pitch, yaw)``, the first
    six OXTS fields. Angles are in ``(-pi, pi]`` (pitch in ``[-pi/2, pi/2]``).
    """
    xp, (T,), dt = _prep(T_imu2enu)
    lat, lon, alt = frame.to_latlon(T[..., :3, 3])
    R = T[..., :3, :3]
    # R = Rz Ry Rx: R[2,0] = -sin p, R[2,1:] = cos p (sin r, cos r), R[:2,0] = cos p (cos y, sin y).
    pitch = xp.arctan2(-R[..., 2, 0], xp.hypot(R[..., 0, 0], R[..., 1, 0]))
    roll = xp.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = xp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return tuple(_out(v, dt) for v in (lat, lon, alt, roll, pitch, yaw))  # type: ignore[return-value]

"""3-DoF vehicle pose on the map and the paper's lateral / longitudinal error metric.

A :class:`MapPose` stores a tensor ``data`` of shape ``(..., 3)`` = (east_m, north_m, yaw_rad):
the position of the vehicle (IMU / OXTS) frame in the local ENU map frame (x east, y north,
z up) and its heading, 0 = east, counter-clockwise positive (OXTS convention, 90 deg = north).
It is an SE(2) element acting as ``T_imu2enu`` restricted to the ground plane; the body axes
are x forward, y left. Roll, pitch and height are not part of it (they stay at their GPS/IMU
values and are passed to :meth:`MapPose.to_se3`).

Errors follow ``docs/CONVENTIONS.md``: lateral = component of the position error along the
camera's right axis, longitudinal = along its forward axis, both projected on the ground plane;
yaw error is the wrapped heading difference. Angles are radians everywhere except the ``yaw_deg``
output of :func:`pose_errors`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from .pose import ArrayLike, Pose, _atan2, _common, euler_zyx_to_R, wrap_angle
from .wrapper import TensorWrapper


class MapPose(TensorWrapper):
    """Batched planar pose (east, north, yaw) of the vehicle in the ENU map frame."""

    param_dim = 3

    # ---- constructors ----------------------------------------------------------------------
    @classmethod
    def from_xy_yaw(cls, xy: ArrayLike, yaw: ArrayLike) -> MapPose:
        """From positions (..., 2) (east, north) and headings (...); batch dims broadcast."""
        xy, yaw = _common(xy, yaw)
        xy, yaw = torch.as_tensor(xy), torch.as_tensor(yaw)
        batch = torch.broadcast_shapes(xy.shape[:-1], yaw.shape)
        return cls(torch.cat([xy.expand(*batch, 2), yaw.expand(batch)[..., None]], -1))

    @classmethod
    def from_numpy(cls, array: np.ndarray | Sequence[Any]) -> MapPose:
        """From an array (..., 3) of (east, north, yaw); keeps the array's float dtype."""
        return cls(torch.as_tensor(np.asarray(array)))

    @classmethod
    def from_se3(cls, pose: Pose) -> MapPose:
        """Planar part of ``T_imu2enu``: (t_x, t_y) and the ZYX-Euler yaw atan2(R10, R00)."""
        R = pose.R
        yaw = torch.atan2(R[..., 1, 0], R[..., 0, 0])
        return cls(torch.cat([pose.t[..., :2], yaw[..., None]], -1))

    @classmethod
    def identity(
        cls,
        batch_shape: Sequence[int] | int = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> MapPose:
        if isinstance(batch_shape, int):
            batch_shape = (batch_shape,)
        dtype = dtype or torch.get_default_dtype()
        return cls(torch.zeros((*batch_shape, 3), dtype=dtype, device=device))

    # ---- accessors -------------------------------------------------------------------------
    @property
    def xy(self) -> torch.Tensor:
        """(east, north) in metres, (..., 2)."""
        return self.data[..., :2]

    @property
    def yaw(self) -> torch.Tensor:
        """Heading in rad (...), 0 = east, CCW positive."""
        return self.data[..., 2]

    def _repr_unbatched(self) -> str:
        e, n, y = self.data.tolist()
        return f"MapPose(east={e:.3f}, north={n:.3f}, yaw={math.degrees(y):.3f} deg)"

    # ---- SE(2) group operations (gtsam.Pose2 semantics) ------------------------------------
    def _cs(self) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.cos(self.yaw), torch.sin(self.yaw)

    def compose(self, delta: MapPose) -> MapPose:
        """``self * delta``: apply an increment expressed in the body frame (x fwd, y left)."""
        c, s = self._cs()
        dx, dy = delta.xy.unbind(-1)
        x = self.xy[..., 0] + c * dx - s * dy
        y = self.xy[..., 1] + s * dx + c * dy
        return MapPose(torch.stack([x, y, wrap_angle(self.yaw + delta.yaw)], -1))

    def between(self, other: MapPose) -> MapPose:
        """``self^-1 * other``: the pose of ``other`` in the body frame of ``self``."""
        c, s = self._cs()
        dx, dy = (other.xy - self.xy).unbind(-1)
        bx = c * dx + s * dy
        by = -s * dx + c * dy
        return MapPose(torch.stack([bx, by, wrap_angle(other.yaw - self.yaw)], -1))

    def inv(self) -> MapPose:
        c, s = self._cs()
        x, y = self.xy.unbind(-1)
        return MapPose(torch.stack([-(c * x + s * y), s * x - c * y, wrap_angle(-self.yaw)], -1))

    def perturb(
        self, d_lateral: ArrayLike, d_longitudinal: ArrayLike, d_yaw: ArrayLike = 0.0
    ) -> MapPose:
        """Offset in the vehicle's own axes: lateral positive to the RIGHT of the heading,
        longitudinal along the heading; ``d_yaw`` (rad) is added to the heading.

        Equivalent to ``self.compose(MapPose((d_longitudinal, -d_lateral, d_yaw)))``.
        """
        kw = {"dtype": self.dtype, "device": self.device}
        d_lat = torch.as_tensor(d_lateral, **kw)
        d_lon = torch.as_tensor(d_longitudinal, **kw)
        d_yaw = torch.as_tensor(d_yaw, **kw)
        c, s = self._cs()
        # right axis r = (sin h, -cos h), forward axis f = (cos h, sin h)
        x = self.xy[..., 0] + d_lat * s + d_lon * c
        y = self.xy[..., 1] - d_lat * c + d_lon * s
        yaw = wrap_angle(self.yaw + d_yaw)
        batch = torch.broadcast_shapes(x.shape, y.shape, yaw.shape)
        return MapPose(torch.stack([x.expand(batch), y.expand(batch), yaw.expand(batch)], -1))

    def to_se3(
        self, roll: ArrayLike = 0.0, pitch: ArrayLike = 0.0, height: ArrayLike = 0.0
    ) -> Pose:
        """``T_imu2enu`` with R = Rz(yaw) Ry(pitch) Rx(roll) and t = (east, north, height)."""
        kw = {"dtype": self.dtype, "device": self.device}
        roll = torch.as_tensor(roll, **kw)
        pitch = torch.as_tensor(pitch, **kw)
        height = torch.as_tensor(height, **kw)
        R = euler_zyx_to_R(roll, pitch, self.yaw)
        batch = torch.broadcast_shapes(self.shape, height.shape, R.shape[:-2])
        t = torch.cat([self.xy.expand(*batch, 2), height.expand(batch)[..., None]], -1)
        return Pose.from_Rt(R, t)


# --------------------------------------------------------------------------------------------
# Headings and error metrics (torch or numpy).
# --------------------------------------------------------------------------------------------
def heading_of(R_x2enu: ArrayLike, axis: int = 0) -> Any:
    """Heading (rad, 0 = east, CCW) of body axis ``axis`` (0, 1, 2 = x, y, z) of a frame whose
    orientation in ENU is ``R_x2enu`` (..., 3, 3), projected on the ground plane.

    E.g. ``heading_of(T_cam2enu.R, 2)`` for a camera (z forward) or ``heading_of(R_imu2enu, 0)``
    for the vehicle (x forward), which equals the OXTS yaw.
    """
    (R,) = _common(R_x2enu)
    return _atan2(R[..., 1, axis], R[..., 0, axis])


def lateral_longitudinal(d_en: ArrayLike, heading: ArrayLike) -> tuple[Any, Any]:
    """Split ground-plane offsets ``d_en`` (..., 2) (east, north) into (lateral, longitudinal):
    components along the right axis r = (sin h, -cos h) and the forward axis f = (cos h, sin h)
    of heading ``h`` (...). Torch in, torch out; otherwise numpy.
    """
    d_en, heading = _common(d_en, heading)
    lib = torch if isinstance(d_en, torch.Tensor) else np
    c, s = lib.cos(heading), lib.sin(heading)
    de, dn = d_en[..., 0], d_en[..., 1]
    return de * s - dn * c, de * c + dn * s


def _pose_array(p: Any) -> Any:
    return p.data if isinstance(p, MapPose) else p


def position_error(est: Any, gt: Any) -> Any:
    """Ground-plane distance (...) in m between the positions of map poses ``est`` and ``gt``
    (:class:`MapPose` or arrays (..., >= 2) starting with east, north). Torch if any input is
    torch / MapPose, numpy otherwise."""
    e, g = _common(_pose_array(est), _pose_array(gt))
    d = e[..., :2] - g[..., :2]
    hypot = torch.hypot if isinstance(d, torch.Tensor) else np.hypot
    return hypot(d[..., 0], d[..., 1])


def yaw_error(est: Any, gt: Any) -> Any:
    """Wrapped yaw difference ``est - gt`` (...) in rad, in (-pi, pi], of map poses
    (:class:`MapPose` or arrays (..., 3)). Torch if any input is torch / MapPose, numpy
    otherwise."""
    e, g = _common(_pose_array(est), _pose_array(gt))
    return wrap_angle(e[..., 2] - g[..., 2])


def pose_errors(est: Any, gt: Any, heading_gt: ArrayLike | None = None) -> dict[str, Any]:
    """Signed errors of estimated vs. ground-truth map poses (take ``abs`` for the paper's stats).

    ``est`` and ``gt`` are :class:`MapPose` or arrays (..., 3) of (east, north, yaw).
    ``heading_gt`` (rad) is the heading of the axes the position error is decomposed in, by
    default ``gt.yaw``; pass the ground-truth camera heading (``heading_of(R_cam2enu, 2)``) for
    the camera-axes metric. Returns ``lateral`` (m, positive = estimate right of the truth),
    ``longitudinal`` (m, positive = estimate ahead) and ``yaw_deg`` (wrapped est - gt, degrees).
    Torch if any input is torch / MapPose, numpy otherwise.
    """
    inputs = [_pose_array(est), _pose_array(gt)]
    if heading_gt is not None:
        inputs.append(heading_gt)
    inputs = _common(*inputs)
    e, g = inputs[0], inputs[1]
    heading = inputs[2] if heading_gt is not None else g[..., 2]
    lat, lon = lateral_longitudinal(e[..., :2] - g[..., :2], heading)
    dyaw = yaw_error(e, g)
    yaw_deg = torch.rad2deg(dyaw) if isinstance(dyaw, torch.Tensor) else np.degrees(dyaw)
    return {"lateral": lat, "longitudinal": lon, "yaw_deg": yaw_deg}

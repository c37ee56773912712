"""Batched SE(3) poses and rotation helpers.

A :class:`Pose` stores a tensor ``data`` of shape ``(..., 12)``: the rotation matrix R flattened
row-major (9 values) followed by the translation t (3 values). Leading dimensions are the batch.
Naming follows ``docs/CONVENTIONS.md``: ``T_a2b`` maps points from frame ``a`` to frame ``b``,
``p_b = T_a2b * p_a`` (or ``T_a2b.transform(p_a)``) and ``T_b2c @ T_a2b = T_a2c``.

The rotation helpers (:func:`rot_x`, :func:`euler_zyx_to_R`, :func:`wrap_angle`, ...) accept
torch tensors or numpy arrays / Python scalars and return the same library's type.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from .wrapper import TensorWrapper, _as_float_tensor

ArrayLike = torch.Tensor | np.ndarray | float | Sequence[Any]


# --------------------------------------------------------------------------------------------
# Backend helpers (torch or numpy).
# --------------------------------------------------------------------------------------------
def _as_float_array(x: Any) -> np.ndarray:
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    return a


def _is_torch(*xs: Any) -> bool:
    return any(isinstance(x, torch.Tensor) for x in xs)


def _common(*xs: Any) -> tuple[Any, ...]:
    """Convert all inputs to torch (promoting to a common float dtype) if any is a tensor."""
    if _is_torch(*xs):
        ref = [x for x in xs if isinstance(x, torch.Tensor)]
        dtype = ref[0].dtype if ref[0].is_floating_point() else torch.get_default_dtype()
        for r in ref[1:]:
            if r.is_floating_point():
                dtype = torch.promote_types(dtype, r.dtype)
        return tuple(_as_float_tensor(x, dtype=dtype, device=ref[0].device) for x in xs)
    return tuple(_as_float_array(x) for x in xs)


def _atan2(y: Any, x: Any) -> Any:
    return torch.atan2(y, x) if isinstance(y, torch.Tensor) else np.arctan2(y, x)


def _stack(xs: Sequence[Any], axis: int) -> Any:
    return torch.stack(list(xs), axis) if isinstance(xs[0], torch.Tensor) else np.stack(xs, axis)


def _mat3(rows: Sequence[Sequence[Any]]) -> Any:
    """Build (..., 3, 3) from a 3x3 nested list of same-shaped arrays."""
    return _stack([_stack(r, -1) for r in rows], -2)


# --------------------------------------------------------------------------------------------
# Angles and elementary rotations.
# --------------------------------------------------------------------------------------------
def wrap_angle(a: ArrayLike) -> Any:
    """Wrap angles (rad) to (-pi, pi]. Torch in, torch out; otherwise numpy."""
    two_pi = 2 * math.pi
    if isinstance(a, torch.Tensor):
        a = a if a.is_floating_point() else a.to(torch.get_default_dtype())
        w = math.pi - torch.remainder(math.pi - a, two_pi)
        # remainder can round up to exactly 2*pi, which would give -pi.
        return torch.where(w <= -math.pi, w + two_pi, w)
    a = _as_float_array(a)
    w = math.pi - np.remainder(math.pi - a, two_pi)
    return np.where(w <= -math.pi, w + two_pi, w)


def _rot(a: ArrayLike, axis: int) -> Any:
    (a,) = _common(a)
    if isinstance(a, torch.Tensor):
        c, s = torch.cos(a), torch.sin(a)
        o, z = torch.ones_like(a), torch.zeros_like(a)
    else:
        c, s = np.cos(a), np.sin(a)
        o, z = np.ones_like(a), np.zeros_like(a)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return _mat3(rows)


def rot_x(a: ArrayLike) -> Any:
    """Rotation about x by angle ``a`` (rad); shape ``a.shape + (3, 3)``."""
    return _rot(a, 0)


def rot_y(a: ArrayLike) -> Any:
    """Rotation about y by angle ``a`` (rad); shape ``a.shape + (3, 3)``."""
    return _rot(a, 1)


def rot_z(a: ArrayLike) -> Any:
    """Rotation about z by angle ``a`` (rad); shape ``a.shape + (3, 3)``."""
    return _rot(a, 2)


def euler_zyx_to_R(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Any:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (the OXTS / KITTI devkit convention), batched."""
    roll, pitch, yaw = _common(roll, pitch, yaw)
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def R_to_euler_zyx(R: ArrayLike, eps: float = 1e-9) -> tuple[Any, Any, Any]:
    """Inverse of :func:`euler_zyx_to_R`: ``(roll, pitch, yaw)`` with pitch in [-pi/2, pi/2].

    At gimbal lock (|cos(pitch)| < eps) only roll - yaw (or roll + yaw) is defined; yaw is then
    set to 0 and roll absorbs the whole rotation about the vertical.
    """
    (R,) = _common(R)
    r00, r01, r10, r11 = R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    sqrt = torch.sqrt if isinstance(R, torch.Tensor) else np.sqrt
    where = torch.where if isinstance(R, torch.Tensor) else np.where
    cp = sqrt(r00 * r00 + r10 * r10)
    pitch = _atan2(-r20, cp)
    lock = cp < eps
    yaw = where(lock, 0 * r10, _atan2(r10, r00))
    # With yaw = 0 at pitch = +-pi/2: R[0,1] = +-sin(roll), R[1,1] = cos(roll), sign = -R[2,0].
    roll = where(lock, _atan2(-r20 * r01, r11), _atan2(r21, r22))
    return roll, pitch, yaw


def skew(v: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix ``[v]_x`` (..., 3, 3) such that ``[v]_x w = v x w``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack(
        [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)],
        -2,
    )


def so3_exp(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula R = I + A [w]_x + B [w]_x^2, stable and differentiable at 0."""
    theta2 = (aa * aa).sum(-1)
    small = theta2 < torch.finfo(aa.dtype).eps ** 0.5
    # Evaluate the exact branch on a safe angle so its backward pass has no 0/0 where unused.
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    half_sinc = torch.sin(theta / 2) / theta  # 2 sin^2(th/2)/th^2 avoids 1 - cos cancellation
    a_exact = torch.sin(theta) / theta
    b_exact = 2 * half_sinc * half_sinc
    a_taylor = 1 - theta2 / 6 + theta2 * theta2 / 120
    b_taylor = 0.5 - theta2 / 24 + theta2 * theta2 / 720
    A = torch.where(small, a_taylor, a_exact)[..., None, None]
    B = torch.where(small, b_taylor, b_exact)[..., None, None]
    K = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + A * K + B * (K @ K)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle (rad, in [0, pi]) of rotation matrices (..., 3, 3)."""
    # atan2(|sin|, cos) is accurate for small angles, unlike acos((trace - 1) / 2).
    cos = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2
    w = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        -1,
    )
    sin = torch.linalg.vector_norm(w, dim=-1) / 2
    return torch.atan2(sin, cos)


# --------------------------------------------------------------------------------------------
# SE(3) pose.
# --------------------------------------------------------------------------------------------
class Pose(TensorWrapper):
    """Batched rigid transform ``T_a2b``: ``p_b = R p_a + t``; ``data`` is (..., 12)."""

    param_dim = 12

    # ---- constructors ----------------------------------------------------------------------
    @classmethod
    def from_Rt(cls, R: ArrayLike, t: ArrayLike) -> Pose:
        """From rotation (..., 3, 3) and translation (..., 3); batch dims broadcast."""
        R, t = _common(R, t)
        if not isinstance(R, torch.Tensor):
            R, t = torch.as_tensor(R), torch.as_tensor(t)
        if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
            raise ValueError(f"bad shapes R {tuple(R.shape)}, t {tuple(t.shape)}")
        batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
        R = R.expand(*batch, 3, 3).reshape(*batch, 9)
        t = t.expand(*batch, 3)
        return cls(torch.cat([R, t], -1))

    @classmethod
    def from_4x4(cls, T: ArrayLike) -> Pose:
        """From homogeneous matrices (..., 4, 4) (or (..., 3, 4)); the last row is ignored."""
        T = _as_float_tensor(T)
        return cls.from_Rt(T[..., :3, :3], T[..., :3, 3])

    @classmethod
    def from_aa(cls, aa: ArrayLike, t: ArrayLike) -> Pose:
        """From an axis-angle vector (..., 3) (angle = norm, rad) and translation (..., 3)."""
        aa, t = _common(aa, t)
        aa, t = torch.as_tensor(aa), torch.as_tensor(t)
        return cls.from_Rt(so3_exp(aa), t)

    @classmethod
    def identity(
        cls,
        batch_shape: Sequence[int] | int = (),
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> Pose:
        """Identity poses of the given batch shape."""
        if isinstance(batch_shape, int):
            batch_shape = (batch_shape,)
        dtype = dtype or torch.get_default_dtype()
        unit = torch.tensor([1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0], dtype=dtype, device=device)
        return cls(unit.expand(*batch_shape, 12).clone())

    # ---- accessors -------------------------------------------------------------------------
    @property
    def R(self) -> torch.Tensor:
        """Rotation matrices (..., 3, 3)."""
        return self.data[..., :9].reshape(*self.shape, 3, 3)

    @property
    def t(self) -> torch.Tensor:
        """Translations (..., 3)."""
        return self.data[..., 9:]

    def _repr_unbatched(self) -> str:
        angle, _ = self.magnitude()
        return (
            f"Pose(t={self.t.tolist()}, angle={math.degrees(float(angle)):.4f} deg, "
            f"dtype={self.dtype})"
        )

    # ---- group operations ------------------------------------------------------------------
    def inv(self) -> Pose:
        """Inverse transform: ``T_a2b.inv() = T_b2a``."""
        Rt = self.R.transpose(-1, -2)
        return Pose.from_Rt(Rt, -(Rt @ self.t[..., None])[..., 0])

    def __matmul__(self, other: Pose) -> Pose:
        """Composition ``T_b2c @ T_a2b = T_a2c``; batch dims broadcast."""
        if not isinstance(other, Pose):
            return NotImplemented
        R = self.R @ other.R
        t = (self.R @ other.t[..., None])[..., 0] + self.t
        return Pose.from_Rt(R, t)

    def transform(self, p: ArrayLike) -> torch.Tensor:
        """Apply the transform to points.

        ``p`` is (..., N, 3), the leading dims broadcasting against the batch shape; the result
        is (broadcast(...), N, 3). A single point of shape (3,) gives (*batch, 3). To transform
        one point per pose, pass ``p[..., None, :]`` (the shape alone cannot tell a batch of
        single points from one shared point set).
        """
        if not isinstance(p, torch.Tensor):
            p = _as_float_tensor(p, dtype=self.dtype, device=self.device)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must have shape (..., 3), got {tuple(p.shape)}")
        if p.ndim == 1:
            return self.transform(p[None])[..., 0, :]
        dtype = torch.promote_types(self.dtype, p.dtype)
        R, t, p = self.R.to(dtype), self.t.to(dtype), p.to(dtype)
        return p @ R.transpose(-1, -2) + t[..., None, :]

    def __mul__(self, p: ArrayLike) -> torch.Tensor:
        """``T_a2b * p_a`` is ``T_a2b.transform(p_a)`` (the notation of CONVENTIONS.md)."""
        if isinstance(p, Pose):
            raise TypeError("compose poses with @, not *")
        return self.transform(p)

    def magnitude(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(rotation angle in rad, translation norm), each of the batch shape."""
        return rotation_angle(self.R), torch.linalg.vector_norm(self.t, dim=-1)

    # ---- conversions -----------------------------------------------------------------------
    def to_4x4(self) -> torch.Tensor:
        """Homogeneous matrices (..., 4, 4)."""
        top = torch.cat([self.R, self.t[..., None]], -1)
        bottom = torch.zeros((*self.shape, 1, 4), dtype=self.dtype, device=self.device)
        bottom[..., 0, 3] = 1
        return torch.cat([top, bottom], -2)

    def numpy(self) -> np.ndarray:
        """Homogeneous matrices (..., 4, 4) as a numpy array."""
        return self.to_4x4().detach().cpu().numpy()

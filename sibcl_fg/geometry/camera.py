"""Batched pinhole camera model.

A :class:`Camera` stores a tensor ``data`` of shape ``(..., 6)`` = (width, height, fx, fy, cx, cy).
Points are in the camera frame (x right, y down, z forward, as the rectified KITTI cameras).
Pixel-centre convention: the centre of pixel (0, 0) is at uv = (0, 0), as for OpenCV and the
KITTI ``P_rect`` matrices, so pixel (i, j) covers [i - 0.5, i + 0.5] x [j - 0.5, j + 0.5] and the
image area is [-0.5, w - 0.5] x [-0.5, h - 0.5].
"""

from __future__ import annotations

import torch

from .pose import ArrayLike
from .wrapper import TensorWrapper, _as_float_tensor


class Camera(TensorWrapper):
    """Batched pinhole intrinsics (width, height, fx, fy, cx, cy)."""

    param_dim = 6
    eps = 1e-3  # minimum depth (m) of a valid point; smaller depths are clamped to it

    # ---- constructors ----------------------------------------------------------------------
    @classmethod
    def from_K(cls, K: ArrayLike, width: ArrayLike, height: ArrayLike) -> Camera:
        """From intrinsic matrices (..., 3, 3) (a 3x4 ``P_rect`` also works) and image size."""
        K = _as_float_tensor(K)
        kw = {"dtype": K.dtype, "device": K.device}
        w, h = torch.as_tensor(width, **kw), torch.as_tensor(height, **kw)
        params = [w, h, K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]]
        batch = torch.broadcast_shapes(*(p.shape for p in params))
        return cls(torch.stack([p.expand(batch) for p in params], -1))

    # ---- accessors -------------------------------------------------------------------------
    @property
    def size(self) -> torch.Tensor:
        """(width, height) in pixels, (..., 2)."""
        return self.data[..., 0:2]

    @property
    def f(self) -> torch.Tensor:
        """(fx, fy) in pixels, (..., 2)."""
        return self.data[..., 2:4]

    @property
    def c(self) -> torch.Tensor:
        """Principal point (cx, cy) in pixels, (..., 2)."""
        return self.data[..., 4:6]

    @property
    def K(self) -> torch.Tensor:
        """Intrinsic matrices (..., 3, 3)."""
        fx, fy, cx, cy = self.data[..., 2:6].unbind(-1)
        z, o = torch.zeros_like(fx), torch.ones_like(fx)
        rows = [[fx, z, cx], [z, fy, cy], [z, z, o]]
        return torch.stack([torch.stack(r, -1) for r in rows], -2)

    def _repr_unbatched(self) -> str:
        w, h, fx, fy, cx, cy = self.data.tolist()
        return f"Camera({w:g}x{h:g}, f=({fx:.3f}, {fy:.3f}), c=({cx:.3f}, {cy:.3f}))"

    # ---- image-size changes ----------------------------------------------------------------
    def scale(self, s: ArrayLike) -> Camera:
        """Intrinsics of the image resized by ``s`` (scalar, (sx, sy) or (..., 2)).

        New size = size * s, f' = f * s and c' = (c + 0.5) * s - 0.5: pixel edges (not centres)
        scale, which keeps the pixel-centre convention.
        """
        s = torch.as_tensor(s, dtype=self.dtype, device=self.device)
        if s.ndim == 0:
            s = s.expand(2)
        size, f, c = self.size * s, self.f * s, (self.c + 0.5) * s - 0.5
        return Camera(torch.cat([size, f, c], -1))

    def crop(self, left: ArrayLike, top: ArrayLike, width: ArrayLike, height: ArrayLike) -> Camera:
        """Intrinsics of the crop [left, left + width) x [top, top + height) (integer pixels)."""
        kw = {"dtype": self.dtype, "device": self.device}
        vals = [torch.as_tensor(v, **kw) for v in (left, top, width, height)]
        batch = torch.broadcast_shapes(self.shape, *(v.shape for v in vals))
        left, top, width, height = (v.expand(batch) for v in vals)
        offset = torch.stack([left, top], -1)
        size = torch.stack([width, height], -1)
        return Camera(torch.cat([size, self.f.expand(*batch, 2), self.c - offset], -1))

    # ---- projection ------------------------------------------------------------------------
    def in_image(self, uv: torch.Tensor) -> torch.Tensor:
        """Whether uv (..., N, 2) lies in the inclusive image area [-0.5, size - 0.5]."""
        size = self.size[..., None, :]
        return ((uv >= -0.5) & (uv <= size - 0.5)).all(-1)

    def project(self, p: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        """Project camera-frame points (..., N, 3) to pixels.

        Returns ``uv`` (..., N, 2) and ``valid`` (..., N): depth > ``eps`` and uv inside the
        image area (see :meth:`in_image`). Depths below ``eps`` are clamped so that points
        behind the camera give finite (meaningless) uv rather than inf / NaN.
        """
        p = _as_float_tensor(p) if not isinstance(p, torch.Tensor) else p
        z = p[..., 2]
        z_safe = z.clamp(min=self.eps)
        uv = p[..., :2] / z_safe[..., None] * self.f[..., None, :] + self.c[..., None, :]
        valid = (z > self.eps) & self.in_image(uv)
        return uv, valid

    def J_project(self, p: ArrayLike) -> torch.Tensor:
        """Analytic Jacobian d(uv)/d(p) of :meth:`project`, (..., N, 2, 3)."""
        p = _as_float_tensor(p) if not isinstance(p, torch.Tensor) else p
        x, y, z = p.unbind(-1)
        clamped = z < self.eps
        z_safe = z.clamp(min=self.eps)
        fx, fy = (v[..., None] for v in self.f.unbind(-1))
        inv_z = 1 / z_safe
        zero = torch.zeros_like(inv_z * fx)
        # Where the depth is clamped, uv does not depend on z (matches autograd of project).
        du_dz = torch.where(clamped, zero, -fx * x * inv_z * inv_z)
        dv_dz = torch.where(clamped, zero, -fy * y * inv_z * inv_z)
        row_u = torch.stack([fx * inv_z, zero, du_dz], -1)
        row_v = torch.stack([zero, fy * inv_z, dv_dz], -1)
        return torch.stack([row_u, row_v], -2)

    def unproject(self, uv: ArrayLike, depth: ArrayLike) -> torch.Tensor:
        """Back-project pixels uv (..., N, 2) at depths (..., N) (along z) to points (..., N, 3)."""
        uv = _as_float_tensor(uv) if not isinstance(uv, torch.Tensor) else uv
        depth = torch.as_tensor(depth, dtype=uv.dtype, device=uv.device)
        xy = (uv - self.c[..., None, :]) / self.f[..., None, :]
        depth = depth[..., None]
        batch = torch.broadcast_shapes(xy.shape[:-1], depth.shape[:-1])
        return torch.cat([xy * depth, depth.expand(*batch, 1)], -1)

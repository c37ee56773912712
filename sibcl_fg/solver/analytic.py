"""An analytic test problem for the LM solver: satellite feature maps rendered at every level
from a smooth multi-channel plane-wave field, ground features taken from the same field at the
points' true positions, attention 1. The true pose is known exactly, so convergence and speed
can be measured without a network (tests and `scripts/bench_solver.py` share it)."""

from __future__ import annotations

import math

import torch

from sibcl_fg.geometry.satellite import SatelliteProjection
from sibcl_fg.solver.lm import LevelInput


def field(xy: torch.Tensor, freqs: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """Unit-norm features (..., 2K) of ENU positions (..., 2): cos / sin of K plane waves."""
    a = xy @ freqs.T + phase
    return torch.cat([torch.cos(a), torch.sin(a)], -1) / math.sqrt(freqs.shape[0])


def make_scene(
    B: int,
    N: int,
    S: int = 512,
    gamma: float = 0.2,
    strides: tuple[int, ...] = (16, 4, 1),
    channels: tuple[int, ...] = (128, 128, 32),
    wavelengths: tuple[tuple[float, float], ...] = ((40, 80), (10, 30), (3, 10)),
    offset: tuple[float, float] = (5.0, 20.0),
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
) -> dict:
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    proj = SatelliteProjection.from_gamma(torch.full((B,), gamma, dtype=torch.float64), S)
    pose_gt = torch.stack([rand(B) * 6 - 3, rand(B) * 6 - 3, (rand(B) * 2 - 1) * math.pi], -1)
    ang = rand(B) * 2 * math.pi
    sign = torch.where(rand(B) < 0.5, -1.0, 1.0)
    d = torch.stack(
        [offset[0] * torch.cos(ang), offset[0] * torch.sin(ang), sign * math.radians(offset[1])],
        -1,
    )
    pts = torch.stack([rand(B, N) * 45 - 5, rand(B, N) * 40 - 20, rand(B, N) * 4 - 1.5], -1)
    c, s = torch.cos(pose_gt[:, 2:3]), torch.sin(pose_gt[:, 2:3])
    xy = torch.stack([c * pts[..., 0] - s * pts[..., 1], s * pts[..., 0] + c * pts[..., 1]], -1)
    xy = xy + pose_gt[:, None, :2]
    levels = []
    c0 = (S - 1) / 2
    for st, C, (lo, hi) in zip(strides, channels, wavelengths, strict=True):
        K = C // 2
        lam = lo + (hi - lo) * rand(K)
        th = rand(K) * 2 * math.pi
        freqs = (2 * math.pi / lam)[:, None] * torch.stack([torch.cos(th), torch.sin(th)], -1)
        phase = rand(K) * 2 * math.pi
        W = S // st
        u = (torch.arange(W, dtype=torch.float64) + 0.5) * st - 0.5  # crop pixel of feature px
        grid = torch.stack(torch.meshgrid((u - c0) * gamma, -(u - c0) * gamma, indexing="xy"), -1)
        fmap = field(grid, freqs, phase).permute(2, 0, 1)[None].expand(B, -1, -1, -1)
        levels.append(
            LevelInput(
                F_sat=fmap.to(dtype).contiguous(memory_format=torch.channels_last),
                A_sat=torch.ones(B, 1, W, W, dtype=dtype),
                f_grd=field(xy, freqs, phase).to(dtype),
                a_grd=torch.ones(B, N, dtype=dtype),
                grd_valid=torch.ones(B, N, dtype=torch.bool),
            )
        )
    return {
        "points": pts.to(dtype),
        "mask": torch.ones(B, N, dtype=torch.bool),
        "proj": proj.to(dtype),
        "S": S,
        "pose_gt": pose_gt.to(dtype),
        "pose_init": (pose_gt + d).to(dtype),
        "levels": levels,
    }

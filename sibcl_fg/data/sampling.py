"""Initial (prior) poses: the coarse pose a localizer starts from, drawn around the truth.

Offsets are ``(d_lat_m, d_lon_m, d_yaw_rad)`` in the true pose's own axes, as
:meth:`MapPose.perturb` takes them: lateral positive to the RIGHT of the heading, longitudinal
positive along the heading (forward), yaw added to the heading (counter-clockwise seen from
above, OXTS convention). They are applied to the IMU (OXTS) pose of a sample, ``pose_gt``.

* :func:`sample_init_offset`: uniform in the box ``+-lateral_m x +-longitudinal_m x +-yaw_deg``
  (paper: 10 m, 10 m, 30 deg), a pure function of ``(seed, frame key)``.
* :func:`split_offsets_to_init`: the three fixed numbers ``a b c`` in ``[-1, 1]`` that follow a
  HighlyAccurate test line (``<date>/<drive>/<frame>.png a b c``). HighlyAccurate rotates the
  satellite patch so that the true heading points right (east in the rotated image), then
  resamples it with PIL's affine map ``out(x, y) = in(x - 20 a / gamma, y + 20 b / gamma)``
  (its ``gt_shift_x = -a``, ``gt_shift_y = -b``, coefficients ``(1, 0, gt_shift_x * r, 0, 1,
  -gt_shift_y * r)``), then rotates it by ``10 c`` degrees counter-clockwise about the centre
  and takes the centre as the prior. The output centre shows the input point ``(-20 a, +20 b)``
  m from the truth in the truth's axes (x forward, image y down = right of an east-pointing
  heading), and the rotation turns the content, truth heading included, by ``+10 c`` deg
  relative to the fixed prior. So the prior is ``-20 a`` m along and ``+20 b`` m to the right
  of the true heading, turned by ``-10 c`` deg: ``(d_lat, d_lon, d_yaw) = (+20 b, -20 a,
  -10 c deg)``. Equivalently, ``a`` is the
  truth's forward offset from the prior and ``b`` its offset to the prior's left, as
  HighlyAccurate's comments say ("right as positive, parallel to the heading" for x, "up as
  positive" for y, after their minus signs). HighlyAccurate applies the shift to the camera
  position (its patches are moved by the GPS-to-camera lever first); applied to the IMU pose
  here, the two priors differ by at most ``|lever| * |d_yaw|`` (~0.2 m on KITTI).
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from sibcl_fg.config import check_range
from sibcl_fg.geometry.map_pose import MapPose

HIGHLY_ACCURATE_SCALE = (20.0, 20.0, 10.0)
"""HighlyAccurate test-line scales: longitudinal m, lateral m, yaw deg (line order a, b, c)."""

MAX_INIT_OFFSET_M = 1000.0
"""m: the widest prior half-width (a prior further off is outside any satellite crop)."""


@dataclass
class InitPoseConfig:
    """The box the initial pose is drawn from, around the true pose (in its own axes)."""

    lateral_m: float = 10.0  # m, half-width, positive to the right of the heading
    longitudinal_m: float = 10.0  # m, half-width, along the heading
    yaw_deg: float = 30.0  # deg, half-width
    seed: int = 0  # with the frame key, fixes every draw
    distribution: Literal["uniform"] = "uniform"

    def __post_init__(self) -> None:
        # "lateral_m: ..." -> from_dict names the dotted key (``data.sample.init.lateral_m``)
        check_range("lateral_m", self.lateral_m, ge=0, le=MAX_INIT_OFFSET_M)
        check_range("longitudinal_m", self.longitudinal_m, ge=0, le=MAX_INIT_OFFSET_M)
        check_range("yaw_deg", self.yaw_deg, ge=0, le=180)


def frame_rng(frame_key: str, seed: int, stream: int = 0) -> np.random.Generator:
    """A generator seeded from ``(seed, crc32(frame_key)[, stream])``: reproducible per frame.

    ``stream = 0`` is the one :func:`sample_init_offset` uses; other streams give independent
    draws for the same frame (``build_sample`` samples LiDAR points from stream 1).
    """
    key = zlib.crc32(str(frame_key).encode("utf-8"))
    entropy = [int(seed) & 0xFFFFFFFF, key] + ([int(stream)] if stream else [])
    return np.random.default_rng(entropy)


def sample_init_offset(frame_key: str, cfg: InitPoseConfig) -> tuple[float, float, float]:
    """``(d_lat_m, d_lon_m, d_yaw_rad)`` uniform in the box of ``cfg``, reproducible per frame
    (the same ``frame_key`` and ``cfg.seed`` always give the same offset)."""
    if cfg.distribution != "uniform":
        raise ValueError(f"unknown init distribution {cfg.distribution!r}; use 'uniform'")
    u = frame_rng(frame_key, cfg.seed).uniform(-1.0, 1.0, 3)
    return (
        float(u[0] * cfg.lateral_m),
        float(u[1] * cfg.longitudinal_m),
        float(math.radians(u[2] * cfg.yaw_deg)),
    )


def apply_offset(pose_gt: MapPose, d_lat: float, d_lon: float, d_yaw: float) -> MapPose:
    """The prior ``pose_gt.perturb(d_lat, d_lon, d_yaw)``: moved ``d_lat`` m to the right of
    and ``d_lon`` m along the true heading, heading turned by ``d_yaw`` rad (CCW)."""
    return pose_gt.perturb(d_lat, d_lon, d_yaw)


def split_offsets_to_init(
    values: Sequence[float] | np.ndarray,
    scale: tuple[float, float, float] = HIGHLY_ACCURATE_SCALE,
) -> tuple[float, float, float]:
    """A HighlyAccurate test line's ``(a, b, c)`` -> ``(d_lat_m, d_lon_m, d_yaw_rad)`` for
    :func:`apply_offset`: ``(+scale[1] b, -scale[0] a, -radians(scale[2] c))`` (see the module
    docstring for the derivation of the signs)."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"expected three finite numbers (a, b, c), got {values!r}")
    a, b, c = (float(x) for x in v)
    return scale[1] * b, -scale[0] * a, -math.radians(scale[2] * c)


__all__ = [
    "HIGHLY_ACCURATE_SCALE",
    "MAX_INIT_OFFSET_M",
    "InitPoseConfig",
    "apply_offset",
    "frame_rng",
    "sample_init_offset",
    "split_offsets_to_init",
]

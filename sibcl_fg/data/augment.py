"""Training augmentations of a :class:`Sample`: photometric jitter and satellite rotation.

* Photometric (separately for the ground image and the satellite crop): brightness (gain),
  contrast (blend with the mean grey), saturation (blend with the per-pixel grey), hue (a
  rotation of the chroma in YIQ space), gamma and additive Gaussian noise. Every factor is
  drawn from a ``torch.Generator``, so an augmentation is a pure function of its seed.
* Satellite rotation: the crop is rotated by an angle ``a`` (counter-clockwise on the north-up
  image, i.e. about the ENU up axis) around its reference pixel ``sat_proj.c``, which is the
  origin of the sample's local frame. That is a rotation of the local frame: every map point
  ``x`` moves to ``Rz(a) x``, so the poses become ``(Rz(a) xy, yaw + a)`` (both the truth and the
  prior: the prior's offset in the vehicle frame is unchanged). LiDAR points, camera, roll and
  pitch do not change, so points projected with the new pose land on the same content. The
  crop is no longer north-up: the angle is recorded in ``ids["sat_rotation_rad"]`` (to return
  a pose on the rotated crop to north-up ENU, rotate its position by ``-a`` and subtract ``a``
  from its yaw). Points whose true satellite pixel leaves the rotated crop are masked out.

All operations are vectorised torch (one 3 x 3 colour matrix for the photometric part,
``affine_grid`` + ``grid_sample`` for the rotation); images are (3, H, W) float tensors in
[0, 1]. Inputs are never modified.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F

from sibcl_fg.data.sample import Sample
from sibcl_fg.geometry.map_pose import MapPose
from sibcl_fg.geometry.pose import wrap_angle
from sibcl_fg.geometry.satellite import body_to_sat_uv

_RGB_TO_YIQ = torch.tensor(
    [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]],
    dtype=torch.float64,
)
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)
_GREY = torch.tensor([0.299, 0.587, 0.114])


@dataclass
class PhotometricConfig:
    """Ranges of the photometric jitter (0 disables a component)."""

    brightness: float = 0.2  # gain uniform in [1 - b, 1 + b]
    contrast: float = 0.2  # blend factor uniform in [1 - c, 1 + c] around the mean grey
    saturation: float = 0.2  # blend factor uniform in [1 - s, 1 + s] around the grey
    hue: float = 0.03  # chroma rotation uniform in [-h, h] turns (1 = 360 deg)
    gamma: float = 0.15  # exponent uniform in [1 - g, 1 + g]
    noise_std: float = 0.01  # Gaussian noise, sigma uniform in [0, noise_std]
    p: float = 1.0  # probability of applying the jitter at all


@dataclass
class AugmentConfig:
    """Training augmentations; ``enabled=False`` returns samples untouched."""

    enabled: bool = True
    ground: PhotometricConfig = field(default_factory=PhotometricConfig)
    satellite: PhotometricConfig = field(default_factory=PhotometricConfig)
    sat_rotation_deg: float = 10.0  # max |angle| of the satellite rotation (0: none)
    seed: int = 0


def derive_seed(*parts: object) -> int:
    """A 63-bit seed from any printable parts (stable across processes and Python runs)."""
    text = "\x1f".join(str(p) for p in parts).encode()
    return int.from_bytes(hashlib.sha256(text).digest()[:8], "little") & ((1 << 63) - 1)


def _generator(seed: int | torch.Generator) -> torch.Generator:
    if isinstance(seed, torch.Generator):
        return seed
    return torch.Generator().manual_seed(int(seed))


def _uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return float(lo + (hi - lo) * torch.rand((), generator=gen, dtype=torch.float64))


def adjust_hue(image: torch.Tensor, turns: float) -> torch.Tensor:
    """Rotate the chroma of (3, H, W) RGB by ``turns`` of a full circle (YIQ rotation)."""
    a = 2.0 * math.pi * turns
    c, s = math.cos(a), math.sin(a)
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)
    M = (_YIQ_TO_RGB @ rot @ _RGB_TO_YIQ).to(image.dtype)
    return torch.einsum("ij,jhw->ihw", M, image)


def colour_matrix(
    brightness: float, contrast: float, saturation: float, hue_turns: float, mean_grey: float
) -> tuple[torch.Tensor, float]:
    """``(A, t)`` with ``A x + t`` = gain, then contrast about the mean grey, then saturation
    about the per-pixel grey, then the hue rotation (all affine in RGB, so they fold into one
    3 x 3 matrix; a grey pixel stays grey under saturation and hue)."""
    w = _GREY.to(torch.float64)
    S = saturation * torch.eye(3, dtype=torch.float64) + (1.0 - saturation) * torch.ones(3, 1,
        dtype=torch.float64) @ w[None]  # fmt: skip
    a = 2.0 * math.pi * hue_turns
    c, s = math.cos(a), math.sin(a)
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)
    H = _YIQ_TO_RGB @ rot @ _RGB_TO_YIQ
    A = contrast * brightness * (H @ S)
    # the contrast offset (1 - c) * b * mean is grey, which S and H leave unchanged
    return A, (1.0 - contrast) * brightness * mean_grey


def photometric(
    image: torch.Tensor, cfg: PhotometricConfig, seed: int | torch.Generator
) -> torch.Tensor:
    """Jitter a (3, H, W) RGB image in [0, 1]; returns a new tensor clamped to [0, 1].

    Brightness, contrast, saturation and hue are applied as one colour matrix (see
    :func:`colour_matrix`), then the result is clamped, raised to the gamma and noised.
    """
    gen = _generator(seed)
    draws = torch.rand(7, generator=gen, dtype=torch.float64)  # one draw per component
    if float(draws[0]) >= cfg.p:
        return image.clone()
    x = image.to(torch.float32)

    def factor(k: int, r: float) -> float:
        return 1.0 + r * (2.0 * float(draws[k]) - 1.0) if r > 0 else 1.0

    b, c, sat = factor(1, cfg.brightness), factor(2, cfg.contrast), factor(3, cfg.saturation)
    hue = cfg.hue * (2.0 * float(draws[4]) - 1.0) if cfg.hue > 0 else 0.0
    if (b, c, sat, hue) != (1.0, 1.0, 1.0, 0.0):
        mean = float(torch.einsum("c,chw->", _GREY.to(x.dtype), x)) / max(x[0].numel(), 1)
        A, t = colour_matrix(b, c, sat, hue, mean)
        x = torch.einsum("ij,jhw->ihw", A.to(x.dtype), x) + t
    else:
        x = x.clone()  # the in-place steps below must not touch the caller's image
    x = x.clamp_(0.0, 1.0)
    if cfg.gamma > 0:
        x = x.pow_(factor(5, cfg.gamma))
    if cfg.noise_std > 0:
        sigma = cfg.noise_std * float(draws[6])
        x = x.add_(torch.randn(x.shape, generator=gen, dtype=x.dtype), alpha=sigma)
    return x.clamp_(0.0, 1.0).to(image.dtype)


def rotate_about(image: torch.Tensor, center: torch.Tensor, angle: float) -> torch.Tensor:
    """Rotate a (C, H, W) north-up image by ``angle`` rad counter-clockwise about ``center``.

    ``center`` is (u, v) in the pixel-centre convention (pixel (0, 0) centre at (0, 0)). The
    content at ENU offset ``x`` from the centre moves to ``Rz(angle) x``; pixels that come from
    outside the image are 0.
    """
    _, H, W = image.shape
    c, s = math.cos(angle), math.sin(angle)
    cu, cv = float(center[0]), float(center[1])
    # output pixel (u', v') samples source pixel c + R (u' - c, v' - c) with
    # R = [[cos, -sin], [sin, cos]] in (u, v): the source offset is R(-angle) in ENU (v south)
    rot = torch.tensor(
        [[c, -s, cu - c * cu + s * cv], [s, c, cv - s * cu - c * cv], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    # normalised grid coordinates (align_corners=True) <-> pixels
    sx, sy = max(W - 1, 1) / 2.0, max(H - 1, 1) / 2.0
    D = torch.tensor([[sx, 0.0, sx], [0.0, sy, sy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    theta = (torch.linalg.inv(D) @ rot @ D)[:2].to(torch.float32)
    x = image[None].to(torch.float32)
    grid = F.affine_grid(theta[None], list(x.shape), align_corners=True)
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[0].to(image.dtype)


def rotate_map_pose(pose: MapPose, angle: float) -> MapPose:
    """``(Rz(angle) xy, yaw + angle)``: a pose after the local frame is rotated by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    x, y = pose.xy[..., 0], pose.xy[..., 1]
    xy = torch.stack([c * x - s * y, s * x + c * y], -1)
    return MapPose.from_xy_yaw(xy, wrap_angle(pose.yaw + angle))


def sat_uv_of_points(sample: Sample, pose: MapPose | None = None) -> torch.Tensor:
    """(N, 2) satellite pixels of the sample's LiDAR points under ``pose`` (default: truth)."""
    pose = sample.pose_gt if pose is None else pose
    return body_to_sat_uv(sample.points_level(), pose.data, sample.sat_proj)


def rotate_satellite(sample: Sample, angle: float) -> Sample:
    """The sample with its satellite crop and its local frame rotated by ``angle`` rad."""
    sat = rotate_about(sample.satellite, sample.sat_proj.c, angle)
    ids = dict(sample.ids)
    ids["sat_rotation_rad"] = float(ids.get("sat_rotation_rad", 0.0)) + float(angle)
    out = replace(
        sample,
        satellite=sat,
        pose_gt=rotate_map_pose(sample.pose_gt, angle),
        pose_init=rotate_map_pose(sample.pose_init, angle),
        ids=ids,
    )
    uv = sat_uv_of_points(out)
    return replace(out, points_mask=sample.points_mask & sample.sat_proj.valid(uv))


class Augmentation:
    """Callable ``aug(sample, seed) -> Sample`` applying :class:`AugmentConfig`."""

    def __init__(self, cfg: AugmentConfig | None = None) -> None:
        self.cfg = cfg or AugmentConfig()

    def seed_for(self, key: object, epoch: int = 0) -> int:
        """The seed of one frame in one epoch (stable across workers and runs)."""
        return derive_seed(self.cfg.seed, key, epoch)

    def __call__(self, sample: Sample, seed: int | torch.Generator) -> Sample:
        cfg = self.cfg
        if not cfg.enabled:
            return sample
        gen = _generator(seed)
        g_seed, s_seed = (int(v) for v in torch.randint(0, 2**62, (2,), generator=gen))
        angle = 0.0
        if cfg.sat_rotation_deg > 0:
            angle = math.radians(_uniform(gen, -cfg.sat_rotation_deg, cfg.sat_rotation_deg))
        out = replace(
            sample,
            image=photometric(sample.image, cfg.ground, g_seed),
            satellite=photometric(sample.satellite, cfg.satellite, s_seed),
        )
        if angle != 0.0:
            out = rotate_satellite(out, angle)
        else:  # same ids keys in every augmented sample, so batches collate
            out.ids = {**out.ids, "sat_rotation_rad": float(out.ids.get("sat_rotation_rad", 0.0))}
        return out


__all__ = [
    "AugmentConfig",
    "Augmentation",
    "PhotometricConfig",
    "adjust_hue",
    "colour_matrix",
    "derive_seed",
    "photometric",
    "rotate_about",
    "rotate_map_pose",
    "rotate_satellite",
    "sat_uv_of_points",
]

"""GaFE: the Geometric-align Feature Extractor of SIBCL (paper Sec. III-A), a U-Net.

Encoder (``vgg.py``): VGG16 / VGG19 in torchvision's layout or the light CPU encoder, skips at
strides 1, 2, 4, 8, 16. Decoder: from the stride-16 skip down to the finest output stride, per
stride ``s``: 2x bilinear upsampling (``align_corners=False``, which keeps the pixel-centre
geometry below), concatenation with the encoder skip at ``s``, one 3x3 conv-BN-ReLU.

Outputs, one per entry of ``strides`` (coarse to fine, default 16, 4, 1 with 128, 128, 32
channels, as the public code): a 1x1 conv of the decoder features to ``channels[l]`` gives the
un-normalised features ``U``; the returned features are ``U / ||U||`` per pixel and the
attention is ``sigmoid(conv1x1(U))`` (one channel, in (0, 1)).

Input: RGB in [0, 1] (the Sample convention), normalised inside with ImageNet's mean and std.
Any ``H x W`` works: the normalised image is padded on the right and bottom (replicate) to a
multiple of 16 and each output is cropped back to ``ceil(H / s) x ceil(W / s)``. Because all
downsampling is 2x2 pooling and all upsampling is half-pixel bilinear, a feature pixel
``(u_l, v_l)`` at stride ``s`` is centred on the image point ``uv = (u_l + 0.5) * s - 0.5``
(pixel ``(0, 0)`` centred at ``uv = (0, 0)``), i.e. ``uv_l = (uv + 0.5) / s - 0.5``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .vgg import SKIP_STRIDES, VGGEncoder, conv_bn_relu, load_vgg_state_dict, make_encoder

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PAD_MULTIPLE = 16  # px: the encoder's coarsest stride

DECODER_CHANNELS = {
    "light": {8: 96, 4: 64, 2: 32, 1: 16},
    "vgg16": {8: 256, 4: 128, 2: 64, 1: 32},
    "vgg19": {8: 256, 4: 128, 2: 64, 1: 32},
}
"""Width of the decoder's conv-BN-ReLU at each stride, per encoder."""


def feature_uv(uv: torch.Tensor, stride: int | float) -> torch.Tensor:
    """Image pixel coordinates -> coordinates in a GaFE level of ``stride``."""
    return (uv + 0.5) / stride - 0.5


def sample_image_points(feat: torch.Tensor, uv: torch.Tensor, stride: int | float) -> torch.Tensor:
    """Bilinear samples ``(B, N, C)`` of a ground level ``(B, C, H_l, W_l)`` of ``stride`` at image
    pixels ``uv`` ``(B, N, 2)``; out-of-image points get the border value (mask them)."""
    h_l, w_l = feat.shape[-2:]
    uv_l = feature_uv(uv, stride)
    den = uv.new_tensor([max(w_l - 1, 1), max(h_l - 1, 1)])
    grid = (2.0 * uv_l / den - 1.0).to(feat.dtype)[:, None]
    out = F.grid_sample(feat, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, 0].transpose(1, 2)


def check_levels(strides: Sequence[int], channels: Sequence[int]) -> None:
    if len(strides) == 0 or len(strides) != len(channels):
        raise ValueError(f"strides {tuple(strides)} and channels {tuple(channels)} must pair up")
    if any(s not in SKIP_STRIDES for s in strides):
        raise ValueError(f"strides must be among {SKIP_STRIDES}, got {tuple(strides)}")
    if list(strides) != sorted(set(strides), reverse=True):
        raise ValueError(f"strides must be distinct, coarse to fine, got {tuple(strides)}")
    if any(int(c) < 1 for c in channels):
        raise ValueError(f"channels must be positive, got {tuple(channels)}")


class GaFE(nn.Module):
    """U-Net feature and attention extractor.

    ``forward(image (B, 3, H, W))`` -> list, coarse to fine, of
    ``(features (B, C_l, ceil(H/s), ceil(W/s)) L2-normalised per pixel, attention (B, 1, ...))``.
    """

    def __init__(
        self,
        encoder: str = "light",
        strides: Sequence[int] = (16, 4, 1),
        channels: Sequence[int] = (128, 128, 32),
        pretrained: str | Path | None = None,
    ) -> None:
        super().__init__()
        check_levels(strides, channels)
        self.strides = tuple(int(s) for s in strides)
        self.channels = tuple(int(c) for c in channels)
        self.encoder_name = encoder
        self.encoder = make_encoder(encoder)
        if pretrained is not None:
            if not isinstance(self.encoder, VGGEncoder):
                raise ValueError(
                    f"pretrained weights ({pretrained}) need a VGG encoder, not {encoder!r}"
                )
            load_vgg_state_dict(self.encoder, pretrained)
        skip_ch = dict(zip(SKIP_STRIDES, self.encoder.out_channels, strict=True))
        widths = DECODER_CHANNELS[encoder]
        finest = min(self.strides)
        self.decoder = nn.ModuleDict()
        dec_ch = {16: skip_ch[16]}
        prev = skip_ch[16]
        s = 8
        while s >= finest:
            self.decoder[str(s)] = conv_bn_relu(prev + skip_ch[s], widths[s])
            dec_ch[s] = prev = widths[s]
            s //= 2
        self.adapt = nn.ModuleList(
            nn.Conv2d(dec_ch[s], c, kernel_size=1)
            for s, c in zip(self.strides, self.channels, strict=True)
        )
        self.attention = nn.ModuleList(nn.Conv2d(c, 1, kernel_size=1) for c in self.channels)
        self.channels_last = True  # run CPU convolutions in channels-last memory format
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    @classmethod
    def from_config(cls, cfg: object) -> GaFE:
        """From a :class:`~sibcl_fg.models.sibcl.ModelConfig` (encoder, strides, channels,
        pretrained)."""
        return cls(
            encoder=cfg.encoder,  # type: ignore[attr-defined]
            strides=cfg.strides,  # type: ignore[attr-defined]
            channels=cfg.channels,  # type: ignore[attr-defined]
            pretrained=cfg.pretrained,  # type: ignore[attr-defined]
        )

    def forward(self, image: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"GaFE expects (B, 3, H, W) images, got {tuple(image.shape)}")
        h, w = image.shape[-2:]
        x = (image - self.mean) / self.std
        ph, pw = (-h) % PAD_MULTIPLE, (-w) % PAD_MULTIPLE
        if ph or pw:
            x = F.pad(x, (0, pw, 0, ph), mode="replicate")
        if self.channels_last and x.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)  # faster oneDNN convolutions
        skips = dict(zip(SKIP_STRIDES, self.encoder(x), strict=True))
        dec = {16: skips[16]}
        y = skips[16]
        for key, block in self.decoder.items():
            s = int(key)
            up = F.interpolate(y, scale_factor=2.0, mode="bilinear", align_corners=False)
            y = block(torch.cat([up, skips[s]], dim=1))
            dec[s] = y
        out = []
        for s, adapt, att in zip(self.strides, self.adapt, self.attention, strict=True):
            hs, ws = -(-h // s), -(-w // s)
            u = adapt(dec[s][..., :hs, :ws])
            a = torch.sigmoid(att(u))
            f = F.normalize(u, p=2.0, dim=1, eps=1e-8)
            out.append((f, a))
        return out


__all__ = [
    "DECODER_CHANNELS",
    "GaFE",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "feature_uv",
    "sample_image_points",
]

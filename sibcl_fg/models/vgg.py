"""Encoders of the GaFE U-Net: VGG16 / VGG19 in torchvision's layout, and a light CPU encoder.

VGG (the paper uses VGG19, its public code VGG16): ``VGGEncoder.features`` is an
``nn.Sequential`` with exactly torchvision's ``vgg16().features`` / ``vgg19().features`` indices
(3x3 conv, ReLU, ..., 2x2 max-pool), so the keys of a torchvision ImageNet state dict
(``features.0.weight`` ... ``features.28.bias`` for VGG16) load unchanged with
:func:`load_vgg_state_dict` (its ``classifier.*`` keys are ignored). Nothing is downloaded: the
weights come from a local file (e.g. ``vgg16-397923af.pth``) or stay randomly initialised.

Both encoders return their skip features at strides 1, 2, 4, 8 and 16 (the VGG activations just
before each of the first four max-pools, and after the last conv block). Downsampling is done by
2x2 pooling in both, so a feature pixel ``(u_l, v_l)`` at stride ``s`` is centred on the input
pixel ``uv = (u_l + 0.5) * s - 0.5`` (pixel ``(0, 0)`` centred at ``uv = (0, 0)``); the input size
must be a multiple of 16 (``GaFE`` pads).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sibcl_fg.errors import VGGWeightsError

# fmt: off
VGG_CFGS: dict[str, list[int | str]] = {
    "vgg16": [64, 64, "M", 128, 128, "M", 256, 256, 256, "M",
              512, 512, 512, "M", 512, 512, 512, "M"],
    "vgg19": [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M",
              512, 512, 512, 512, "M", 512, 512, 512, 512, "M"],
}
# fmt: on
"""torchvision's ``cfgs["D"]`` (VGG16) and ``cfgs["E"]`` (VGG19): widths, ``"M"`` = max-pool."""

SKIP_STRIDES = (1, 2, 4, 8, 16)
"""Strides (px) of the skip features every encoder returns, fine to coarse."""

LIGHT_CHANNELS = (16, 32, 64, 96, 128)
"""Widths of the light encoder's five blocks (strides 1, 2, 4, 8, 16)."""


def make_vgg_features(name: str) -> nn.Sequential:
    """torchvision's ``make_layers(cfgs[...], batch_norm=False)``: identical module indices."""
    if name not in VGG_CFGS:
        raise ValueError(f"unknown VGG {name!r}; expected one of {sorted(VGG_CFGS)}")
    layers: list[nn.Module] = []
    c_in = 3
    for v in VGG_CFGS[name]:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(c_in, int(v), kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            c_in = int(v)
    return nn.Sequential(*layers)


def _init_vgg(features: nn.Sequential) -> None:
    """torchvision's VGG initialisation (kaiming normal, fan_out, zero bias)."""
    for m in features.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            nn.init.zeros_(m.bias)


class VGGEncoder(nn.Module):
    """VGG16/19 feature stack returning the skips at strides 1, 2, 4, 8, 16.

    ``features`` keeps all of torchvision's layers (the final max-pool too, it has no
    parameters) so that state dicts match; the forward pass stops before that last pool.
    """

    def __init__(self, name: str = "vgg16") -> None:
        super().__init__()
        self.name = name
        self.features = make_vgg_features(name)
        _init_vgg(self.features)
        pools = [i for i, m in enumerate(self.features) if isinstance(m, nn.MaxPool2d)]
        self._taps = pools  # indices of the pools: skip = input of each pool
        widths = [int(v) for v in VGG_CFGS[name] if v != "M"]
        self.out_channels: tuple[int, ...] = (64, 128, 256, 512, widths[-1])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        skips: list[torch.Tensor] = []
        for i, layer in enumerate(self.features):
            if i in self._taps:
                skips.append(x)
                if len(skips) == len(SKIP_STRIDES):
                    break
            x = layer(x)
        return skips


def conv_bn_relu(c_in: int, c_out: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, padding=k // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class LightEncoder(nn.Module):
    """A small conv-BN-ReLU encoder for CPU use (~0.45 M parameters with the default widths).

    Block 1 (stride 1): two 3x3 conv-BN-ReLU; blocks 2-5: 2x2 max-pool then two 3x3
    conv-BN-ReLU, widths ``channels`` (default 16, 32, 64, 96, 128).
    """

    def __init__(self, channels: Sequence[int] = LIGHT_CHANNELS) -> None:
        super().__init__()
        if len(channels) != len(SKIP_STRIDES):
            raise ValueError(f"LightEncoder needs {len(SKIP_STRIDES)} widths, got {channels}")
        blocks = []
        c_in = 3
        for i, c in enumerate(channels):
            layers: list[nn.Module] = [nn.MaxPool2d(2, 2)] if i > 0 else []
            layers += [conv_bn_relu(c_in, c), conv_bn_relu(c, c)]
            blocks.append(nn.Sequential(*layers))
            c_in = c
        self.blocks = nn.ModuleList(blocks)
        self.out_channels: tuple[int, ...] = tuple(int(c) for c in channels)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        skips = []
        for block in self.blocks:
            x = block(x)
            skips.append(x)
        return skips


def make_encoder(name: str) -> VGGEncoder | LightEncoder:
    """``"light"``, ``"vgg16"`` or ``"vgg19"``."""
    if name == "light":
        return LightEncoder()
    if name in VGG_CFGS:
        return VGGEncoder(name)
    raise ValueError(f"unknown encoder {name!r}; expected 'light', 'vgg16' or 'vgg19'")


def _features_module(model: nn.Module) -> nn.Sequential:
    feats = getattr(model, "features", model)
    if not isinstance(feats, nn.Sequential):
        raise TypeError(
            f"load_vgg_state_dict: expected a VGGEncoder or its features nn.Sequential, "
            f"got {type(model).__name__}"
        )
    return feats


def _short(keys: Sequence[str], n: int = 8) -> str:
    keys = list(keys)
    more = f" ... (+{len(keys) - n} more)" if len(keys) > n else ""
    return ", ".join(keys[:n]) + more


def load_vgg_state_dict(model: nn.Module, path: str | Path) -> nn.Module:
    """Load a local torchvision VGG state dict (``features.<i>.weight`` / ``.bias`` keys).

    ``model`` is a :class:`VGGEncoder` (or anything with a ``features`` ``nn.Sequential``, or
    that ``Sequential`` itself). ``classifier.*`` keys are ignored; a ``module.`` prefix (a
    ``DataParallel`` save) is stripped. The file is read with ``torch.load(weights_only=True)``.
    Raises :class:`VGGWeightsError` naming the file and the offending keys when the file is
    missing or unreadable, when a ``features`` key of the model is absent from the file, when
    the file has ``features`` keys the model lacks (e.g. a VGG19 file for VGG16), or when a
    shape differs. Returns ``model``.
    """
    path = Path(path)
    if not path.is_file():
        raise VGGWeightsError(f"VGG weights file not found: {path}")
    try:
        raw: Any = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any unreadable file gets the same clear message
        raise VGGWeightsError(f"{path}: not a torch state-dict file ({err})") from err
    if isinstance(raw, dict) and "state_dict" in raw and isinstance(raw["state_dict"], dict):
        raw = raw["state_dict"]
    if not isinstance(raw, dict) or not all(isinstance(v, torch.Tensor) for v in raw.values()):
        raise VGGWeightsError(f"{path}: expected a state dict of tensors, got {type(raw).__name__}")
    state = {(k[7:] if k.startswith("module.") else k): v for k, v in raw.items()}
    file_feats = {k[len("features.") :]: v for k, v in state.items() if k.startswith("features.")}
    if not file_feats:
        raise VGGWeightsError(
            f"{path}: no 'features.*' keys (not a torchvision VGG state dict); "
            f"keys: {_short(sorted(state))}"
        )
    feats = _features_module(model)
    own = feats.state_dict()
    missing = sorted(set(own) - set(file_feats), key=_key_order)
    unexpected = sorted(set(file_feats) - set(own), key=_key_order)
    mismatched = [
        f"features.{k} (file {tuple(file_feats[k].shape)}, model {tuple(own[k].shape)})"
        for k in sorted(set(own) & set(file_feats), key=_key_order)
        if file_feats[k].shape != own[k].shape
    ]
    problems = []
    if missing:
        problems.append(f"missing keys: {_short(['features.' + k for k in missing])}")
    if unexpected:
        problems.append(f"unexpected keys: {_short(['features.' + k for k in unexpected])}")
    if mismatched:
        problems.append(f"shape mismatch: {_short(mismatched)}")
    if problems:
        name = getattr(model, "name", "the model")
        raise VGGWeightsError(f"{path} does not fit {name}: " + "; ".join(problems))
    feats.load_state_dict({k: v.to(own[k].dtype) for k, v in file_feats.items()})
    return model


def _key_order(key: str) -> tuple[int, str]:
    head, _, tail = key.partition(".")
    return (int(head), tail) if head.isdigit() else (1 << 30, key)


__all__ = [
    "LIGHT_CHANNELS",
    "SKIP_STRIDES",
    "VGG_CFGS",
    "LightEncoder",
    "VGGEncoder",
    "VGGWeightsError",
    "conv_bn_relu",
    "load_vgg_state_dict",
    "make_encoder",
    "make_vgg_features",
]

"""GaFE and its encoders: torchvision VGG layout, weight loading, output levels."""

from __future__ import annotations

import math

import pytest
import torch

from sibcl_fg.models.gafe import GaFE, feature_uv, sample_image_points
from sibcl_fg.models.vgg import (
    LightEncoder,
    VGGEncoder,
    VGGWeightsError,
    load_vgg_state_dict,
)

# torchvision vgg16().features: (index, out_channels, in_channels) of every conv
VGG16_CONVS = [
    (0, 64, 3), (2, 64, 64), (5, 128, 64), (7, 128, 128), (10, 256, 128), (12, 256, 256),
    (14, 256, 256), (17, 512, 256), (19, 512, 512), (21, 512, 512), (24, 512, 512),
    (26, 512, 512), (28, 512, 512),
]  # fmt: skip
VGG19_CONVS = [
    (0, 64, 3), (2, 64, 64), (5, 128, 64), (7, 128, 128), (10, 256, 128), (12, 256, 256),
    (14, 256, 256), (16, 256, 256), (19, 512, 256), (21, 512, 512), (23, 512, 512),
    (25, 512, 512), (28, 512, 512), (30, 512, 512), (32, 512, 512), (34, 512, 512),
]  # fmt: skip


def _expected(convs: list[tuple[int, int, int]]) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {}
    for i, c_out, c_in in convs:
        out[f"features.{i}.weight"] = (c_out, c_in, 3, 3)
        out[f"features.{i}.bias"] = (c_out,)
    return out


@pytest.mark.parametrize(
    ("name", "convs", "n_layers"), [("vgg16", VGG16_CONVS, 31), ("vgg19", VGG19_CONVS, 37)]
)
def test_vgg_state_dict_matches_torchvision(name: str, convs: list, n_layers: int) -> None:
    enc = VGGEncoder(name)
    got = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert got == _expected(convs)
    assert list(got) == list(_expected(convs))  # same order as torchvision
    assert len(enc.features) == n_layers  # conv / ReLU / max-pool modules, last pool included
    assert isinstance(enc.features[-1], torch.nn.MaxPool2d)


def _torchvision_like_file(enc: VGGEncoder, path) -> dict[str, torch.Tensor]:
    state = {f"features.{k}": v.clone() for k, v in enc.features.state_dict().items()}
    state["classifier.0.weight"] = torch.randn(8, 4)  # ignored (shape irrelevant)
    state["classifier.0.bias"] = torch.randn(8)
    torch.save(state, path)
    return state


def test_vgg_state_dict_round_trip(tmp_path) -> None:
    src = VGGEncoder("vgg16")
    path = tmp_path / "vgg16-397923af.pth"
    state = _torchvision_like_file(src, path)
    dst = VGGEncoder("vgg16")
    assert not torch.equal(dst.features[0].weight, src.features[0].weight)
    load_vgg_state_dict(dst, path)
    for k, v in dst.state_dict().items():
        assert torch.equal(v, state[k]), k
    # GaFE loads it too (pretrained=...)
    g = GaFE("vgg16", pretrained=str(path))
    assert torch.equal(g.encoder.features[28].weight, state["features.28.weight"])


def test_vgg_wrong_files_error_clearly(tmp_path) -> None:
    enc = VGGEncoder("vgg16")
    missing = tmp_path / "nope.pth"
    with pytest.raises(VGGWeightsError, match="nope.pth"):
        load_vgg_state_dict(enc, missing)
    junk = tmp_path / "junk.pth"
    junk.write_text("not a torch file")
    with pytest.raises(VGGWeightsError, match="junk.pth"):
        load_vgg_state_dict(enc, junk)
    # a VGG19 file for VGG16: extra feature keys and shape mismatches are named
    v19 = tmp_path / "vgg19.pth"
    _torchvision_like_file(VGGEncoder("vgg19"), v19)
    with pytest.raises(VGGWeightsError, match=r"vgg19\.pth.*features\.30\.weight") as err:
        load_vgg_state_dict(enc, v19)
    assert "shape mismatch" in str(err.value)
    # a missing key is named
    partial = tmp_path / "partial.pth"
    state = {f"features.{k}": v for k, v in enc.features.state_dict().items()}
    del state["features.28.bias"]
    torch.save(state, partial)
    with pytest.raises(VGGWeightsError, match=r"missing keys: features\.28\.bias"):
        load_vgg_state_dict(enc, partial)
    # no features at all
    other = tmp_path / "other.pth"
    torch.save({"conv.weight": torch.zeros(1)}, other)
    with pytest.raises(VGGWeightsError, match="other.pth"):
        load_vgg_state_dict(enc, other)
    with pytest.raises(ValueError, match="VGG encoder"):
        GaFE("light", pretrained=str(v19))


@pytest.mark.parametrize("name", ["vgg16", "vgg19"])
def test_vgg_skips(name: str) -> None:
    enc = VGGEncoder(name).eval()
    with torch.no_grad():
        skips = enc(torch.rand(1, 3, 32, 48))
    assert [tuple(s.shape[1:]) for s in skips] == [
        (64, 32, 48), (128, 16, 24), (256, 8, 12), (512, 4, 6), (512, 2, 3),
    ]  # fmt: skip


def test_light_encoder_size() -> None:
    enc = LightEncoder()
    n = sum(p.numel() for p in enc.parameters())
    assert 0.3e6 < n < 1.0e6
    g = GaFE("light")
    assert 0.5e6 < sum(p.numel() for p in g.parameters()) < 1.0e6


@pytest.mark.parametrize(
    ("encoder", "h", "w"), [("light", 37, 53), ("light", 80, 256), ("vgg16", 21, 35)]
)
def test_gafe_outputs(encoder: str, h: int, w: int) -> None:
    torch.manual_seed(0)
    g = GaFE(encoder, strides=(16, 4, 1), channels=(128, 128, 32))
    x = torch.rand(2, 3, h, w)
    out = g(x)
    assert len(out) == 3
    for (f, a), s, c in zip(out, (16, 4, 1), (128, 128, 32), strict=True):
        assert f.shape == (2, c, math.ceil(h / s), math.ceil(w / s))
        assert a.shape == (2, 1, math.ceil(h / s), math.ceil(w / s))
        norm = f.norm(dim=1)
        assert torch.allclose(norm, torch.ones_like(norm), atol=1e-5)
        assert bool(((a > 0) & (a < 1)).all())
    # differentiable end to end
    loss = sum(f.sum() + a.sum() for f, a in out)
    loss.backward()
    assert g.encoder.out_channels and all(
        p.grad is not None for p in g.parameters() if p.requires_grad
    )


def test_gafe_other_levels_and_eval() -> None:
    g = GaFE("light", strides=(8, 2), channels=(16, 8)).eval()
    with torch.no_grad():
        out = g(torch.rand(1, 3, 30, 41))
    assert [tuple(f.shape) for f, _ in out] == [(1, 16, 4, 6), (1, 8, 15, 21)]
    with pytest.raises(ValueError):
        GaFE("light", strides=(1, 4), channels=(8, 8))  # not coarse to fine
    with pytest.raises(ValueError):
        GaFE("light", strides=(32,), channels=(8,))
    with pytest.raises(ValueError):
        GaFE("resnet")


def test_pixel_convention_of_level_sampling() -> None:
    """A level pixel (u_l, v_l) at stride s is the image point ((u_l + 0.5) s - 0.5, ...)."""
    s = 4
    h_l, w_l = 5, 7
    v_l, u_l = torch.meshgrid(torch.arange(float(h_l)), torch.arange(float(w_l)), indexing="ij")
    feat = torch.stack([u_l, v_l])[None]  # value = the level coordinate
    uv_img = torch.tensor([[[(3 + 0.5) * s - 0.5, (2 + 0.5) * s - 0.5], [-0.5, -0.5], [10.0, 7.0]]])
    got = sample_image_points(feat, uv_img, s)[0]
    assert torch.allclose(got[0], torch.tensor([3.0, 2.0]))
    assert torch.allclose(got[1], torch.tensor([0.0, 0.0]))  # image corner -> level border
    assert torch.allclose(got[2], feature_uv(uv_img[0, 2], s))
    # 2x2 pooling of a ramp lands exactly on the convention (what the encoder does)
    ramp = torch.arange(16.0).expand(1, 1, 2, 16)
    pooled = torch.nn.functional.avg_pool2d(ramp, 2)[0, 0, 0]
    assert torch.allclose(pooled, (torch.arange(8.0) + 0.5) * 2 - 0.5)


def test_gafe_shift_equivariance() -> None:
    """Shifting the input by 16 px shifts every level by 16 / s pixels (away from borders)."""
    torch.manual_seed(1)
    g = GaFE("light", strides=(16, 4, 1), channels=(8, 8, 8)).eval()
    x = torch.rand(1, 3, 64, 320)
    with torch.no_grad():
        a = g(x)
        b = g(x[..., 16:])  # image shifted left by 16 px
    for (fa, _), (fb, _), s in zip(a, b, (16, 4, 1), strict=True):
        k = 16 // s
        mid = slice(fa.shape[-1] // 2 - 2, fa.shape[-1] // 2 + 2)  # far from the borders
        mid_b = slice(mid.start - k, mid.stop - k)
        assert torch.allclose(fa[..., mid], fb[..., mid_b], atol=1e-4), s

"""Checkpoints: plain data, weights_only loading, clear errors for foreign or unfitting files."""

from __future__ import annotations

import os
import pickle
import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

from sibcl_fg.checkpoint import (
    FORMAT,
    CheckpointError,
    load_checkpoint,
    load_state_checked,
    model_from_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)


@dataclass
class TinyConfig:
    width: int = 4
    levels: tuple[int, ...] = (16, 4)
    solver: dict = field(default_factory=lambda: {"iterations": 3})


class Tiny(torch.nn.Module):
    def __init__(self, cfg: TinyConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or TinyConfig()
        self.conv = torch.nn.Conv2d(3, cfg.width, 3)
        self.bn = torch.nn.BatchNorm2d(cfg.width)
        self.head = torch.nn.Linear(cfg.width, 3)


def _trained(tmp_path: Path) -> tuple[Tiny, torch.optim.Optimizer]:
    torch.manual_seed(0)
    model = Tiny()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.rand(2, 3, 8, 8)
    loss = model.head(model.bn(model.conv(x)).mean((2, 3))).square().sum()
    loss.backward()
    opt.step()
    return model, opt


def test_round_trip_weights_only(tmp_path):
    model, opt = _trained(tmp_path)
    path = save_checkpoint(tmp_path / "ck" / "last.pt", model, TinyConfig(), optimizer=opt,
                           epoch=2, step=17, batch_in_epoch=3, best_val=0.42,
                           train_config={"root": Path("/data"), "sizes": (1, 2)},
                           rng=[rng_state()], world_size=2, batch_size=3)  # fmt: skip
    assert path.is_file()
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]  # no temp file left
    raw = torch.load(path, map_location="cpu", weights_only=True)  # plain data only
    assert raw["format"] == FORMAT
    ckpt = load_checkpoint(path)
    assert ckpt["step"] == 17 and ckpt["epoch"] == 2 and ckpt["batch_in_epoch"] == 3
    assert ckpt["best_val"] == pytest.approx(0.42)
    assert ckpt["model_config"] == {"width": 4, "levels": [16, 4], "solver": {"iterations": 3}}
    assert ckpt["train_config"] == {"root": "/data", "sizes": [1, 2]}
    assert ckpt["world_size"] == 2 and ckpt["batch_size"] == 3
    fresh = Tiny()
    load_state_checked(fresh, ckpt, TinyConfig(), source=path)
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v), k
    opt2 = torch.optim.Adam(fresh.parameters(), lr=1e-3)
    opt2.load_state_dict(ckpt["optimizer"])
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    # a DDP-like wrapper saves the inner module's keys
    wrapper = torch.nn.Module()
    wrapper.module = model
    save_checkpoint(tmp_path / "w.pt", wrapper, TinyConfig())
    assert set(load_checkpoint(tmp_path / "w.pt")["model"]) == set(model.state_dict())


def test_overwrite_is_atomic(tmp_path):
    model, _ = _trained(tmp_path)
    path = tmp_path / "last.pt"
    save_checkpoint(path, model, TinyConfig(), step=1)
    save_checkpoint(path, model, TinyConfig(), step=2)
    assert load_checkpoint(path)["step"] == 2
    assert sorted(os.listdir(tmp_path)) == ["last.pt"]


def test_rng_state_round_trip(tmp_path):
    state = rng_state()
    a = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    save_checkpoint(tmp_path / "r.pt", {}, {}, rng=[state])
    set_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"][0])
    b = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch EVIL_MARKER",))


@pytest.mark.parametrize("kind", ["missing", "text", "bytes", "code", "plain_dict", "tensor"])
def test_not_a_checkpoint_names_the_file(tmp_path, kind, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / f"{kind}.pt"
    if kind == "text":
        path.write_text("hello, I am not a checkpoint\n")
    elif kind == "bytes":
        path.write_bytes(bytes(range(256)) * 4)
    elif kind == "code":
        with open(path, "wb") as f:
            pickle.dump({"format": FORMAT, "model": _Evil()}, f, protocol=2)
    elif kind == "plain_dict":
        torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    elif kind == "tensor":
        torch.save(torch.zeros(3), path)
    with pytest.raises(CheckpointError, match=str(path).replace("\\", "\\\\")) as err:
        load_checkpoint(path)
    assert "not found" in str(err.value) if kind == "missing" else "checkpoint" in str(err.value)
    assert not (tmp_path / "EVIL_MARKER").exists()  # loading never ran the pickled code


def test_mismatched_state_lists_keys_and_shapes(tmp_path):
    model, _ = _trained(tmp_path)
    path = save_checkpoint(tmp_path / "m.pt", model, TinyConfig())
    ckpt = load_checkpoint(path)
    other_cfg = TinyConfig(width=6)
    with pytest.raises(CheckpointError) as err:
        load_state_checked(Tiny(other_cfg), ckpt, other_cfg, source=path)
    msg = str(err.value)
    assert str(path) in msg
    assert "width: 4 in the checkpoint != 6 requested" in msg
    assert "conv.weight: (4, 3, 3, 3) in the checkpoint != (6, 3, 3, 3) in the model" in msg
    # missing / unexpected keys
    ckpt["model"]["extra.weight"] = torch.zeros(1)
    del ckpt["model"]["head.bias"]
    with pytest.raises(CheckpointError) as err:
        load_state_checked(Tiny(), ckpt, TinyConfig(), source=path)
    assert "head.bias" in str(err.value) and "extra.weight" in str(err.value)
    # config differences that keep the weights fitting are allowed and reported
    ckpt = load_checkpoint(path)
    diffs = load_state_checked(Tiny(), ckpt, TinyConfig(solver={"iterations": 5}), source=path)
    assert diffs == ["solver.iterations: 3 in the checkpoint != 5 requested"]


def test_sibcl_model_from_checkpoint_and_mismatched_config(tmp_path):
    from sibcl_fg.models import ModelConfig, SIBCLModel

    cfg = ModelConfig(encoder="light", channels=(8, 8, 4))
    model = SIBCLModel(cfg)
    path = save_checkpoint(tmp_path / "sibcl.pt", model, cfg)
    loaded, ckpt = model_from_checkpoint(path)  # the checkpoint's own config
    assert ckpt["model_config"]["channels"] == [8, 8, 4]
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    other = ModelConfig(encoder="light", channels=(16, 8, 4))
    with pytest.raises(CheckpointError) as err:
        model_from_checkpoint(path, other)
    msg = str(err.value)
    assert str(path) in msg and "channels" in msg and "in the checkpoint !=" in msg
    bad = load_checkpoint(path)
    bad["model_config"]["encodr"] = "light"
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="encodr"):
        model_from_checkpoint(tmp_path / "bad.pt")

"""Nothing the program did not create is deleted or overwritten: the demo's world folder,
training run folders, and training configs that would replace a checkpoint with an
untrained one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sibcl_fg.data.oxts import DataError
from sibcl_fg.demo import DEMO_MARKER, DemoConfig, prepare_data, world_differences


def _world_doc(**command) -> dict:
    from sibcl_fg.synth.export import EXPORT_VERSION
    from sibcl_fg.synth.world import GENERATOR_VERSION

    cmd = {"style": "suburb", "seed": 301, "drives": 1, "frames": 300, "size_m": 400.0,
           "test_style": None, "margin_m": None, **command}  # fmt: skip
    return {
        "generator_version": GENERATOR_VERSION,
        "export_version": EXPORT_VERSION,
        "config": {"command": cmd},
        "towns": [{"role": "main", "drives": [{"folder": "2030_01_16_drive_0001_sync"}]}],
    }


@pytest.fixture
def fake_synthesize(monkeypatch: pytest.MonkeyPatch) -> list[Path]:
    """Replace the world generator by one that writes only ``world.json`` (instant); returns
    the list of folders it was asked to write."""
    from sibcl_fg.synth import export

    calls: list[Path] = []

    def synthesize(out_root, style, seed, n_drives, frames, size_m, **_):
        out_root = Path(out_root)
        calls.append(out_root)
        doc = _world_doc(style=style, seed=seed, drives=n_drives, frames=frames, size_m=size_m)
        out_root.mkdir(parents=True, exist_ok=True)
        (out_root / "world.json").write_text(json.dumps(doc))
        return doc

    monkeypatch.setattr(export, "synthesize", synthesize)
    return calls


def test_demo_never_deletes_a_world_it_did_not_create(tmp_path: Path, fake_synthesize) -> None:
    root = tmp_path / "mine"
    root.mkdir()
    (root / "world.json").write_text(json.dumps(_world_doc(seed=5, frames=20)))
    (root / "notes.txt").write_text("my work")
    with pytest.raises(DataError) as err:
        prepare_data(DemoConfig(data=root, progress=False))
    msg = str(err.value)
    assert str(root) in msg and "seed 5 (wanted 301)" in msg and "frames 20 (wanted >= 300)" in msg
    assert "\n" not in msg
    assert (root / "notes.txt").read_text() == "my work"
    assert json.loads((root / "world.json").read_text())["config"]["command"]["seed"] == 5
    assert fake_synthesize == []  # refused before any generation


def test_demo_replaces_only_its_own_world(tmp_path: Path, fake_synthesize) -> None:
    root = tmp_path / "w"
    _, _, info = prepare_data(DemoConfig(data=root, seed=302, progress=False))
    assert info["world"] == "generated" and (root / DEMO_MARKER).is_file()
    assert not world_differences(root, DemoConfig(data=root, seed=302))
    # a world the demo made with other settings is regenerated in place
    _, _, info = prepare_data(DemoConfig(data=root, seed=301, progress=False))
    assert info["world"] == "generated" and (root / DEMO_MARKER).is_file()
    assert world_differences(root, DemoConfig(data=root, seed=301)) == []
    # an empty folder is filled
    empty = tmp_path / "empty"
    empty.mkdir()
    assert prepare_data(DemoConfig(data=empty, progress=False))[2]["world"] == "generated"


def test_demo_keeps_a_stale_temporary_folder_it_did_not_create(
    tmp_path: Path, fake_synthesize
) -> None:
    root = tmp_path / "w"
    tmp = tmp_path / ".w.tmp"
    tmp.mkdir()
    (tmp / "keep.txt").write_text("not the demo's")
    with pytest.raises(DataError, match=r"\.w\.tmp: exists and was not created by the demo"):
        prepare_data(DemoConfig(data=root, progress=False))
    assert (tmp / "keep.txt").is_file()
    # one the demo left behind (killed while generating) is cleaned
    (tmp / "keep.txt").unlink()
    (tmp / DEMO_MARKER).write_text("")
    (tmp / "half.bin").write_bytes(b"x")
    prepare_data(DemoConfig(data=root, progress=False))
    assert not tmp.exists() and (root / "world.json").is_file()


# --------------------------------------------------------------------------- training
class _TinyModel:
    """Factory of a two-parameter model with SIBCLModel's train interface."""

    def __new__(cls, cfg=None):
        import torch

        class Tiny(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.delta = torch.nn.Parameter(torch.zeros(3))

            def forward(self, batch):
                pose = batch.pose_init.data + self.delta
                n = pose.shape[0]
                return {"pose": pose, "failed": torch.zeros(n, dtype=torch.bool),
                        "covariance": torch.eye(3).expand(n, 3, 3), "timing": {}}  # fmt: skip

            def loss(self, batch, pred):
                d = (pred["pose"] - batch.pose_gt.data).square().mean()
                return {"total": d, "rprb": d, "pab": d, "beta": torch.tensor(0.0)}

        return Tiny()


def _train_cfg(root: Path, **top):
    from sibcl_fg.config import from_dict
    from sibcl_fg.train import TrainConfig

    data = {"root": str(root), "train_split": "train", "val_split": None, "layout": "tiles",
            "sample": {"image_size": [96, 32], "sat_size_px": 64, "n_points": 32}}  # fmt: skip
    return from_dict(TrainConfig, {"data": data, "batch_size": 2, "log_every": 1,
                                   "device": "cpu", **top})  # fmt: skip


def test_train_refuses_a_folder_holding_a_run(synth_root: Path, tmp_path: Path) -> None:
    from sibcl_fg.errors import OutputError
    from sibcl_fg.train import train

    out = tmp_path / "run"
    out.mkdir()
    files = {"last.pt": b"trained for days", "best.pt": b"the best", "log.jsonl": b'{"step": 9}\n'}
    for name, data in files.items():
        (out / name).write_bytes(data)
    for name in files:  # any one of them is a run
        only = tmp_path / f"only_{name}"
        only.mkdir()
        (only / name).write_bytes(files[name])
        with pytest.raises(OutputError, match=f"only_{name}: holds a training run"):
            train(_train_cfg(synth_root, max_steps=1), only, model_factory=_TinyModel,
                  progress=False)  # fmt: skip
    with pytest.raises(OutputError, match=r"--resume.*--force") as err:
        train(_train_cfg(synth_root, max_steps=1), out, model_factory=_TinyModel, progress=False)
    assert "last.pt, best.pt, log.jsonl" in str(err.value)
    assert {n: (out / n).read_bytes() for n in files} == files
    assert not (out / "config.yaml").exists()


def test_train_force_replaces_the_run_without_mixing(synth_root: Path, tmp_path: Path) -> None:
    from sibcl_fg.checkpoint import load_checkpoint
    from sibcl_fg.train import train

    out = tmp_path / "run"
    train(_train_cfg(synth_root, max_steps=2), out, model_factory=_TinyModel, progress=False)
    (out / "best.pt").write_bytes(b"stale best of the earlier run")
    res = train(_train_cfg(synth_root, max_steps=1), out, model_factory=_TinyModel,
                progress=False, force=True)  # fmt: skip
    assert res["step"] == 1 and load_checkpoint(out / "last.pt")["step"] == 1
    assert not (out / "best.pt").exists()  # no validation: no best.pt of this run
    steps = [json.loads(line)["step"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert steps == [1]


@pytest.mark.parametrize(
    ("override", "key"),
    [("max_steps=-3", "max_steps"), ("max_steps=0", "max_steps"), ("epochs=0", "epochs"),
     ("epochs=-1", "epochs")],
)  # fmt: skip
def test_train_config_refuses_runs_without_a_step(override: str, key: str, tmp_path) -> None:
    from sibcl_fg.config import ConfigError
    from sibcl_fg.train import load_train_config

    cfg_file = tmp_path / "train.yaml"
    cfg_file.write_text("batch_size: 2\n")
    with pytest.raises(ConfigError, match=rf"^{cfg_file}: {key}: must be >= 1"):
        load_train_config(cfg_file, [override])
    assert load_train_config(cfg_file, ["max_steps=1", "epochs=1"]).max_steps == 1

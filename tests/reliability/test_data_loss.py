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
    from sibcl_fg.data.synthetic.export import EXPORT_VERSION
    from sibcl_fg.data.synthetic.world import GENERATOR_VERSION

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
    from sibcl_fg.data.synthetic import export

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

"""A world folder is complete or visibly not: ``synth`` marks its output INCOMPLETE until the
last file is written, refuses a non-empty folder (unless ``--force``), and every command that
reads a world refuses a marked one, naming the marker."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from sibcl_fg import cli
from sibcl_fg.data.oxts import DataError
from sibcl_fg.io import INCOMPLETE

TINY = ["--town", "rural", "--seed", "3", "--drives", "1", "--frames", "2", "--size", "60",
        "--margin", "20"]  # fmt: skip
"""``synth`` options of a tiny world (~5 s)."""


def _main(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        cli.main(list(args))
    out, err = capsys.readouterr()
    return exc.value.code, " ".join(re.sub("[│╭╮╰╯─]", " ", out + err).split())  # unwrapped


def _fail_town(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the world generator fail after it started writing (a crash, a kill)."""
    from sibcl_fg.synth import town

    def boom(*args, **kwargs):
        raise RuntimeError("killed")

    monkeypatch.setattr(town, "generate_town", boom)


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "world"
    with pytest.raises(SystemExit) as exc:
        cli.main(["synth", *TINY, "--out", str(out)])
    assert exc.value.code == 0
    return out


def test_synth_removes_the_marker_when_done(tiny_world: Path) -> None:
    assert (tiny_world / "world.json").is_file()
    assert not (tiny_world / INCOMPLETE).exists()


def test_failed_synth_leaves_a_marked_folder(monkeypatch, tmp_path: Path) -> None:
    from sibcl_fg.synth.export import synthesize

    _fail_town(monkeypatch)
    with pytest.raises(RuntimeError, match="killed"):
        synthesize(tmp_path / "w", style="rural", seed=3, n_drives=1, frames=2, size_m=60.0)
    assert (tmp_path / "w" / INCOMPLETE).is_file()


def test_synth_refuses_a_non_empty_folder(capsys, monkeypatch, tiny_world: Path) -> None:
    before = sorted(p.name for p in tiny_world.iterdir())
    code, text = _main(capsys, "synth", *TINY, "--out", str(tiny_world))
    assert code == 2 and "--out" in text and "is not empty" in text and "--force" in text
    assert sorted(p.name for p in tiny_world.iterdir()) == before
    mine = tiny_world.parent / "notes"
    mine.mkdir()
    (mine / "a.txt").write_text("mine")
    code, text = _main(capsys, "synth", *TINY, "--out", str(mine))
    assert code == 2 and (mine / "a.txt").read_text() == "mine" and not (mine / INCOMPLETE).exists()
    # --force writes into it: a run that dies there leaves it marked
    _fail_town(monkeypatch)
    with pytest.raises(RuntimeError, match="killed"):
        cli.main(["synth", *TINY, "--out", str(mine), "--force"])
    assert (mine / INCOMPLETE).is_file() and (mine / "a.txt").read_text() == "mine"


@pytest.fixture
def marked(tmp_path: Path) -> Path:
    root = tmp_path / "half"
    root.mkdir()
    (root / "world.json").write_text("{}")
    (root / INCOMPLETE).write_text("")
    return root


def test_readers_refuse_a_marked_world(capsys, marked: Path, tmp_path: Path) -> None:
    want = f"sibcl-fg: error: {marked / INCOMPLETE}: the folder was not completely written"
    split = tmp_path / "split.txt"
    split.write_text("2030_01_01/2030_01_01_drive_0001_sync/0000000000.png\n")
    train_cfg = tmp_path / "train.yaml"
    train_cfg.write_text(f"data:\n  root: {marked}\n")
    for args in (
        ["smooth", "--data", str(marked), "--drive", "2030_01_01_drive_0001_sync"],
        ["evaluate", "--data", str(marked), "--split", str(split)],
        ["train", "--config", str(train_cfg)],
        ["demo", "--data", str(marked)],
        ["demo", "--data", str(marked), "--drive", "2030_01_01_drive_0001_sync"],
    ):
        code, text = _main(capsys, *args, "--out", str(tmp_path / "out"))
        assert code == 2 and want in text and "Traceback" not in text, (args, text)
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in marked.iterdir()) == [INCOMPLETE, "world.json"]


def test_demo_refuses_a_marked_world(marked: Path) -> None:
    from sibcl_fg.demo import DemoConfig, prepare_data

    with pytest.raises(DataError, match=INCOMPLETE):
        prepare_data(DemoConfig(data=marked, progress=False))
    assert (marked / "world.json").read_text() == "{}"

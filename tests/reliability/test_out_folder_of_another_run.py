"""``evaluate`` and ``smooth`` refuse an ``--out`` folder that holds another kind of run (a
training, a smooth run for evaluate, an evaluation for smooth): they would replace its
config.yaml. A folder of an earlier run of the same command is replaced as before."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from sibcl_fg.cli import app

SPLIT_LINE = "2030_01_01/2030_01_01_drive_0001_sync/0000000000.png\n"


def _run(tmp_path: Path, command: str, out: Path) -> tuple[int, str]:
    data = tmp_path / "no_data"
    if command == "evaluate":
        split = tmp_path / "split.txt"
        split.write_text(SPLIT_LINE)
        args = ["evaluate", "--data", str(data), "--split", str(split), "--out", str(out)]
    else:
        args = ["smooth", "--data", str(data), "--drive", "2030_01_01_drive_0001_sync",
                "--out", str(out), "progress=false"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    text = res.output + ("" if res.exception is None else str(res.exception))
    return res.exit_code, text


def _folder(tmp_path: Path, name: str, files: dict[str, str]) -> Path:
    folder = tmp_path / name
    folder.mkdir()
    for fname, text in files.items():
        (folder / fname).write_text(text)
    return folder


TRAINING = {"config.yaml": "batch_size: 3\n", "log.jsonl": '{"step": 1}\n', "last.pt": "w"}
SMOOTH = {"config.yaml": "mode: single\n", "summary.json": "{}\n", "frames.csv": "frame\n"}
EVALUATION = {"config.yaml": "eval: {}\n", "metrics.json": "{}\n", "per_frame.csv": "index\n"}


@pytest.mark.parametrize(
    ("command", "files"),
    [("evaluate", TRAINING), ("evaluate", SMOOTH), ("smooth", TRAINING), ("smooth", EVALUATION)],
)
def test_another_run_is_refused(tmp_path: Path, command: str, files: dict[str, str]) -> None:
    out = _folder(tmp_path, "run", files)
    code, text = _run(tmp_path, command, out)
    assert code != 0 and f"{out}: holds the config.yaml of another run" in text, text
    assert {p.name: p.read_text() for p in out.iterdir()} == files


@pytest.mark.parametrize(("command", "files"), [("evaluate", EVALUATION), ("smooth", SMOOTH)])
def test_an_earlier_run_of_the_same_command_is_not_refused(
    tmp_path: Path, command: str, files: dict[str, str]
) -> None:
    out = _folder(tmp_path, "run", files)
    code, text = _run(tmp_path, command, out)
    assert "holds the config.yaml" not in text
    assert code != 0 and "no_data" in text  # it went on, to the missing dataset

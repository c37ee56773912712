"""Errors a person reads: bad input ends ``sibcl-fg`` with one or two lines naming the file or
key and exit status 2, without a traceback (``--verbose`` shows it); a bug still shows its
traceback."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sibcl_fg import cli
from sibcl_fg.checkpoint import CheckpointError, load_checkpoint

BIN = Path(sys.executable).parent / "sibcl-fg"


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def _main(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        cli.main(list(args))
    out, err = capsys.readouterr()
    return exc.value.code, out, err


def _one_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert "Traceback" not in err, err
    assert 1 <= len(lines) <= 2, err
    assert lines[-1].startswith("sibcl-fg: error: "), err
    return lines[-1]


def test_command_exits_2_with_one_line(tmp_path: Path) -> None:
    res = subprocess.run([str(BIN), "smooth", "--data", str(tmp_path), "--drive", "d", "step=0"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert _one_error(res.stderr) == "sibcl-fg: error: smooth config: step: must be >= 1, got 0"


def test_verbose_shows_the_traceback(capsys, tmp_path: Path) -> None:
    code, _, err = _main(capsys, "--verbose", "smooth", "--data", str(tmp_path), "--drive", "d",
                         "stop=-1")  # fmt: skip
    assert code == 2 and "Traceback" in err and "ConfigError" in err
    assert err.strip().splitlines()[-1].startswith("sibcl-fg: error: smooth config: stop:")


def test_binary_config_file(capsys, tmp_path: Path) -> None:
    cfg = tmp_path / "smooth.yaml"
    cfg.write_bytes(bytes(range(256)))
    code, _, err = _main(capsys, "smooth", "--data", str(tmp_path), "--drive", "d",
                         "--config", str(cfg))  # fmt: skip
    assert code == 2
    assert _one_error(err) == f"sibcl-fg: error: {cfg}: not a text file (a YAML config expected)"


def test_checkpoint_error_gives_no_unsafe_advice(capsys, tmp_path: Path) -> None:
    evil = tmp_path / "evil.pt"
    torch.save({"format": "sibcl_fg.checkpoint/1", "model": _Evil()}, evil)
    with pytest.raises(CheckpointError) as exc:
        load_checkpoint(evil)
    msg = str(exc.value)
    assert msg.startswith(f"{evil}: not a sibcl_fg checkpoint (it holds objects that loading")
    assert "weights_only" not in msg and "\x1b" not in msg and "\n" not in msg
    assert "add_safe_globals" not in msg and "trust" not in msg
    # a truncated, an empty and a foreign file: one line each, naming the file
    good = tmp_path / "good.pt"
    torch.save({"w": torch.zeros(4)}, good)
    cut, empty, text = tmp_path / "cut.pt", tmp_path / "empty.pt", tmp_path / "text.pt"
    cut.write_bytes(good.read_bytes()[:200])
    empty.write_bytes(b"")
    text.write_bytes(pickle.dumps("hello", protocol=2))
    for path, want in ((cut, "not a readable torch file"), (empty, "the file is empty"),
                       (text, "not a sibcl_fg checkpoint")):  # fmt: skip
        with pytest.raises(CheckpointError) as exc:
            load_checkpoint(path)
        assert str(exc.value).startswith(f"{path}: ") and want in str(exc.value)
        assert "\n" not in str(exc.value) and "weights_only=False" not in str(exc.value)
    split = tmp_path / "split.txt"
    split.write_text("2030_01_01/2030_01_01_drive_0001_sync/0000000000.png\n")
    code, _, err = _main(capsys, "evaluate", "--data", str(tmp_path), "--split", str(split),
                         "--checkpoint", str(evil), "--out", str(tmp_path / "out"))  # fmt: skip
    assert code == 2 and _one_error(err).startswith(f"sibcl-fg: error: {evil}: not a sibcl_fg")


def test_train_into_a_run_folder(capsys, tmp_path: Path) -> None:
    cfg = tmp_path / "train.yaml"
    cfg.write_text("device: cpu\n")
    out = tmp_path / "run"
    out.mkdir()
    (out / "last.pt").write_bytes(b"weeks of training")
    code, _, err = _main(capsys, "train", "--config", str(cfg), "--out", str(out))
    assert code == 2 and f"{out}: holds a training run (last.pt)" in _one_error(err)
    assert (out / "last.pt").read_bytes() == b"weeks of training"


def test_drift_errors_name_the_file_or_option(capsys, tmp_path: Path) -> None:
    gt = tmp_path / "gt.txt"
    gt.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n")
    code, _, err = _main(capsys, "drift", "--gt", str(tmp_path / "none.txt"), "--est", str(gt))
    assert code == 2 and f"{tmp_path / 'none.txt'}: cannot read trajectory file" in _one_error(err)
    binary = tmp_path / "est.bin"
    binary.write_bytes(bytes(range(256)))
    code, _, err = _main(capsys, "drift", "--gt", str(gt), "--est", str(binary))
    assert code == 2 and f"{binary}: not a text file" in _one_error(err)
    code, _, err = _main(capsys, "drift", "--gt", str(gt), "--est", str(gt), "--out", str(tmp_path))
    assert code == 2 and "--out" in err and "is a folder" in err and "Traceback" not in err


def test_bad_option_exits_2_without_traceback(capsys, tmp_path: Path) -> None:
    code, out, err = _main(capsys, "synth", "--frames", "0", "--out", str(tmp_path / "w"))
    assert code == 2 and "--frames" in out + err and "Traceback" not in out + err


def test_a_bug_still_shows_its_traceback(monkeypatch, tmp_path: Path) -> None:
    from sibcl_fg.eval import trajectory

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(trajectory, "drift_report", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        cli.main(["drift", "--gt", str(tmp_path / "a"), "--est", str(tmp_path / "b")])

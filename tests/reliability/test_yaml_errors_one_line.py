"""A config file or an override that is not valid YAML gives a one-line error naming the file
(and the line and column), not PyYAML's several-line text quoting the document."""

from __future__ import annotations

from pathlib import Path

import pytest

from sibcl_fg import cli
from sibcl_fg.config import ConfigError, load_yaml, parse_overrides


def test_broken_file_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "train.yaml"
    path.write_text("model: [1, 2\n  data: {{{\n")
    with pytest.raises(ConfigError) as err:
        load_yaml(path)
    msg = str(err.value)
    assert msg == f"{path}: not valid YAML (expected ',' or ']', but got ':' at line 2, column 7)"


def test_broken_override_is_one_line() -> None:
    with pytest.raises(ConfigError) as err:
        parse_overrides(["stop=[1,"])
    msg = str(err.value)
    assert msg.startswith("override 'stop=[1,': value is not valid YAML (") and "\n" not in msg
    assert "line 1, column" in msg


def test_command_prints_one_line(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    cfg = tmp_path / "train.yaml"
    cfg.write_text("optim:\n  lr: [1e-4\nbatch_size: 2\n")
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--config", str(cfg), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1, err
    assert err[0].startswith(f"sibcl-fg: error: {cfg}: not valid YAML (")

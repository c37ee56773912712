"""``evaluate --init-lateral / --init-longitudinal / --init-yaw`` (the half-widths of the box
the priors are drawn from) are checked before any work: negative or NaN values gave a
ValueError traceback, inf a prior infinitely far, and a yaw half-width over 180 deg means
nothing."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from sibcl_fg.cli import app


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--init-lateral", "-5", "--init-lateral: must be >= 0, got -5.0"),
        ("--init-lateral", "nan", "--init-lateral: must be >= 0, got nan"),
        ("--init-longitudinal", "inf", "--init-longitudinal: must be >= 0, got inf"),
        ("--init-yaw", "-30", "--init-yaw: must be >= 0 and <= 180, got -30.0"),
        ("--init-yaw", "1e9", "--init-yaw: must be >= 0 and <= 180, got 1000000000.0"),
    ],
)
def test_evaluate_refuses_a_nonsense_prior_box(
    tmp_path: Path, option: str, value: str, message: str
) -> None:
    split = tmp_path / "split.txt"
    split.write_text("2030_01_01/2030_01_01_drive_0001_sync/0000000000.png\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["evaluate", "--data", str(tmp_path), "--split", str(split),
                                   "--out", str(out), option, value])  # fmt: skip
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and message in text, text
    assert not out.exists()

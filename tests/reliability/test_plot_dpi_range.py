"""``plot --dpi`` is checked before any work: zero, negative, NaN and inf are refused naming
the option (matplotlib's error or a silent redraw before), and so is a resolution that would
draw ~100000-px figures (memory)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from sibcl_fg.cli import app


@pytest.mark.parametrize("dpi", ["0", "-5", "nan", "inf", "1e6"])
def test_plot_refuses_a_nonsense_dpi(tmp_path: Path, dpi: str) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "notes.txt").write_text("mine")
    res = CliRunner().invoke(app, ["plot", "--run", str(run), "--dpi", dpi])
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and "--dpi: must be > 0 and <= 1000, got" in text, text
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt"]  # nothing drawn


def test_plot_bound_is_generous() -> None:
    from sibcl_fg.cli import PLOT_MAX_DPI

    assert PLOT_MAX_DPI >= 600  # print resolution passes

"""``synth`` refuses sizes and counts that cannot make a world instead of trying: a huge
``--size`` or ``--margin`` (memory grows with the square of the side), a huge ``--frames`` or
``--drives`` (a run that never ends), a negative ``--seed`` (a traceback from numpy). The
generator is replaced by a stand-in that fails the test if it is called."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from sibcl_fg.cli import app


@pytest.fixture
def no_generation(monkeypatch: pytest.MonkeyPatch) -> None:
    from sibcl_fg.synth import export

    def synthesize(*args: object, **kwargs: object) -> None:
        raise AssertionError("synth went on to generate a world")

    monkeypatch.setattr(export, "synthesize", synthesize)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--size", "1e9"], "--size: must be <= 2000 m, got 1000000000.0"),
        (["--margin", "1e9"], "--margin: must be <= 500 m, got 1000000000.0"),
        (["--frames", "1000000000"], "--frames: must be <= 100000, got 1000000000"),
        (["--drives", "1000"], "--drives: must be <= 100, got 1000"),
        (["--seed", "-1"], "--seed: must be >= 0, got -1"),
    ],
)
def test_synth_refuses_what_cannot_be_generated(
    no_generation: None, tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "world"
    res = CliRunner().invoke(app, ["synth", "--out", str(out), *args])
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and message in text, text
    assert not out.exists()

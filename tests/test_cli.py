"""The console script: fast help, version, demo."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from sibcl_fg import __version__

BIN = Path(sys.executable).parent / "sibcl-fg"


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN), *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def test_help_is_fast_and_lists_commands():
    start = time.perf_counter()
    res = _run("--help")
    elapsed = time.perf_counter() - start
    assert res.returncode == 0, res.stderr
    assert "demo" in res.stdout
    assert elapsed < 2.0, f"--help took {elapsed:.2f} s"


def test_help_does_not_import_heavy_modules():
    code = (
        "import sys; from sibcl_fg import cli; "
        "print(sorted(m for m in ('torch', 'gtsam', 'kiss_icp') if m in sys.modules))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.stdout.strip() == "[]", res.stdout + res.stderr


def test_version():
    res = _run("--version")
    assert res.returncode == 0
    assert res.stdout.strip() == f"sibcl-fg {__version__}"


def test_demo_and_plot_help_list_their_options():
    # the demo itself runs end to end in tests/test_demo.py (a tiny drive and model)
    res = _run("demo", "--help")
    assert res.returncode == 0, res.stderr
    for opt in ("--data", "--frames", "--drive", "--checkpoint", "--out"):
        assert opt in res.stdout
    res = _run("plot", "--help")
    assert res.returncode == 0, res.stderr
    assert "--run" in res.stdout


def test_plot_rejects_a_folder_without_results(tmp_path):
    res = _run("plot", "--run", str(tmp_path))
    assert res.returncode != 0
    assert "neither a demo folder" in res.stderr + res.stdout

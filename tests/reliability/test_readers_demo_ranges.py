"""The readers of saved runs (``plot``, ``calibrate``) and the demo's settings refuse bad input
naming the file, line, column or key (exit 2), where they crashed or went on before: a
``frames.csv`` cut mid-row (TypeError), a binary one (UnicodeDecodeError), a cell that is no
number, a table shorter than its run's ``summary.json``, a run without ``summary.json`` (a
killed run, calibrated silently), negative fix variances (fit_cov_scale's raw ValueError), a
demo folder without one of its runs (a report without its rows), the demo's ``plot_dpi`` 0
(matplotlib's ValueError after the whole demo), ``size_m`` -400, ``seed`` -1, ``frames`` 1e12,
and ``evaluate --init-lateral 1e12``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sibcl_fg.cli import app, main
from sibcl_fg.config import ConfigError
from sibcl_fg.errors import DataError
from sibcl_fg.eval.frames_csv import FRAMES_COLUMNS, read_frames_csv

N_FRAMES = 12


def _write_run(d: Path, n: int = N_FRAMES) -> Path:
    """A smooth folder of mode single: ``frames.csv`` (fixes with small errors and a diagonal
    covariance) and ``summary.json``."""
    from sibcl_fg.sequential.records import write_table

    rng = np.random.default_rng(0)
    d.mkdir(parents=True)
    rows = []
    for k in range(n):
        e = rng.normal(0.0, 0.3, 3)
        rows.append({
            "frame": f"{k:010d}", "index": k, "timestamp": 0.1 * k, "dist_m": 1.0 * k,
            "gt_east_m": 1.0 * k, "gt_north_m": 0.0, "gt_yaw_deg": 0.0,
            "fix_east_m": k + e[0], "fix_north_m": e[1], "fix_yaw_deg": e[2],
            "fix_status": "used", "fix_cov_ee": 0.04, "fix_cov_en": 0.0, "fix_cov_ey": 0.0,
            "fix_cov_nn": 0.09, "fix_cov_ny": 0.0, "fix_cov_yy": 1e-4,
        })  # fmt: skip
    write_table(d / "frames.csv", FRAMES_COLUMNS, rows)
    (d / "summary.json").write_text(json.dumps({"mode": "single", "n_frames": n}))
    return d


def _main(*args: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """Exit status and stderr of ``sibcl-fg ARGS`` (the console script's entry point)."""
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    code = exc.value.code
    return (code if isinstance(code, int) else 0), capsys.readouterr().err


def _break(path: Path, how: str) -> int:
    """Break ``path`` (a frames.csv) as ``how``; the line number that is broken (or 0)."""
    text = path.read_text()
    lines = text.splitlines()
    if how == "truncated":  # a writer killed mid-row
        path.write_text(text[: len(text) - len(lines[-1]) // 2 - 1])
        return len(lines)
    if how == "binary":
        path.write_bytes(bytes(range(256)) * 8)
        return 0
    if how == "nul":
        path.write_bytes(text.encode()[:200] + b"\0" + text.encode()[200:])
        return 0
    if how == "extra_field":
        lines[3] += ",7"
        path.write_text("\n".join(lines) + "\n")
        return 4
    if how == "not_a_number":
        cells = lines[5].split(",")
        cells[FRAMES_COLUMNS.index("fix_cov_nn")] = "abc"
        lines[5] = ",".join(cells)
        path.write_text("\n".join(lines) + "\n")
        return 6
    if how == "short_table":  # cut at a line boundary: fewer rows than summary.json says
        path.write_text("\n".join(lines[:-3]) + "\n")
        return 0
    raise AssertionError(how)


# --------------------------------------------------------------------------- frames.csv
@pytest.mark.parametrize(
    ("how", "words"),
    [
        ("truncated", ["fields, the header"]),
        ("binary", ["not a text file"]),
        ("nul", ["not a text file", "NUL byte"]),
        ("extra_field", ["fields, the header"]),
        ("not_a_number", ["column fix_cov_nn", "'abc'"]),
    ],
)
def test_frames_reader_refuses_a_broken_table(tmp_path: Path, how: str, words: list[str]) -> None:
    path = _write_run(tmp_path / "run") / "frames.csv"
    line = _break(path, how)
    with pytest.raises(DataError) as err:
        read_frames_csv(path)
    msg = str(err.value)
    assert msg.startswith(str(path)), msg
    assert all(w in msg for w in words), msg
    if line:
        assert f"line {line}" in msg, msg


@pytest.mark.parametrize("how", ["truncated", "binary", "not_a_number", "short_table"])
@pytest.mark.parametrize("command", ["plot", "calibrate"])
def test_plot_and_calibrate_refuse_a_broken_frames_csv(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, how: str
) -> None:
    run = _write_run(tmp_path / "run")
    _break(run / "frames.csv", how)
    out = tmp_path / "calib.json"
    args = ["plot", "--run", str(run)] if command == "plot" else [
        "calibrate", "--run", str(run), "--out", str(out)]  # fmt: skip
    code, err = _main(*args, capsys=capsys)
    assert code == 2 and f"{run / 'frames.csv'}:" in err and len(err.splitlines()) == 1, err
    assert not out.exists() and not (run / "report.html").exists()


# --------------------------------------------------------------------------- calibrate
def test_calibrate_refuses_a_run_that_did_not_finish(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _write_run(tmp_path / "run")
    out = tmp_path / "c.json"
    code, _ = _main("calibrate", "--run", str(run), "--out", str(out), capsys=capsys)
    assert code == 0 and json.loads(out.read_text())["n_fixes"] == N_FRAMES  # finished: fitted
    out.unlink()
    (run / "summary.json").unlink()  # killed before its summary.json
    code, err = _main("calibrate", "--run", str(run), "--out", str(out), capsys=capsys)
    assert code == 2 and str(run) in err and "did not finish" in err, err
    assert not out.exists()


@pytest.mark.parametrize("value", ["-0.04", "nan"])
def test_calibrate_refuses_a_negative_fix_variance(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], value: str
) -> None:
    run = _write_run(tmp_path / "run")
    lines = (run / "frames.csv").read_text().splitlines()
    k = FRAMES_COLUMNS.index("fix_cov_ee")
    rows = [",".join(c[:k] + [value] + c[k + 1 :]) for c in (ln.split(",") for ln in lines[1:])]
    (run / "frames.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    code, err = _main("calibrate", "--run", str(run), "--out", str(tmp_path / "c.json"),
                      capsys=capsys)  # fmt: skip
    assert code == 2 and f"{run / 'frames.csv'}: row 1" in err and "fix_cov_ee" in err, err


def test_calibrate_refuses_covariances_that_are_not_positive_definite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = _write_run(tmp_path / "run")
    lines = (run / "frames.csv").read_text().splitlines()
    k = FRAMES_COLUMNS.index("fix_cov_en")  # |cov_en| > sqrt(cov_ee * cov_nn): not PD
    rows = [",".join(c[:k] + ["5"] + c[k + 1 :]) for c in (ln.split(",") for ln in lines[1:])]
    (run / "frames.csv").write_text("\n".join([lines[0], *rows]) + "\n")
    code, err = _main("calibrate", "--run", str(run), "--out", str(tmp_path / "c.json"),
                      capsys=capsys)  # fmt: skip
    assert code == 2 and "positive-definite" in err and str(run) in err, err


# --------------------------------------------------------------------------- plot
def test_plot_refuses_a_demo_folder_without_one_of_its_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sibcl_fg.eval.runs import DEMO_KIND

    demo = tmp_path / "demo"
    for mode in ("odometry", "single"):  # no offline/
        _write_run(demo / mode)
    (demo / "summary.json").write_text(json.dumps({"kind": DEMO_KIND}))
    code, err = _main("plot", "--run", str(demo), capsys=capsys)
    assert code == 2 and f"{demo / 'offline'}:" in err and "missing" in err, err
    assert not (demo / "report.html").exists() and not (demo / "plots").exists()


# --------------------------------------------------------------------------- demo settings
@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("plot_dpi=0", "plot_dpi: must be >= 10 and <= 1000, got 0.0"),
        ("plot_dpi=-1", "plot_dpi: must be >= 10 and <= 1000, got -1.0"),
        ("plot_dpi=1e12", "plot_dpi: must be >= 10 and <= 1000, got 1000000000000.0"),
        ("size_m=-400", "size_m: must be > 0 and <= 2000, got -400.0"),
        ("size_m=0", "size_m: must be > 0 and <= 2000, got 0.0"),
        ("size_m=1e12", "size_m: must be > 0 and <= 2000, got 1000000000000.0"),
        ("seed=-1", "seed: must be >= 0, got -1"),
        ("frames=1000000000000", "frames: must be >= 2 and <= 100000, got 1000000000000"),
        ("start=99999", "start + frames: must be <= 100000, got 100299"),
    ],
)
def test_demo_config_range_checks(override: str, message: str) -> None:
    from sibcl_fg.demo import load_demo_config

    with pytest.raises(ConfigError) as err:
        load_demo_config(None, [override])
    assert str(err.value).startswith(f"demo config: {message}"), err.value


def test_demo_config_keeps_values_in_range() -> None:
    from sibcl_fg.demo import load_demo_config, pick_frames

    cfg = load_demo_config(None, ["plot_dpi=600", "size_m=2000", "seed=0", "frames=100000"],
                           drive="2030_01_01_drive_0001_sync")  # fmt: skip
    assert (cfg.plot_dpi, cfg.size_m, cfg.seed, cfg.frames) == (600.0, 2000.0, 0, 100000)
    assert load_demo_config(None, ["start=1000000000000"], drive="d").start == 10**12  # no synth
    names = ["a", "b", "c"]
    assert pick_frames(names, 10**12) == names  # frame_figures beyond the frames: all of them


def test_demo_refuses_huge_frames_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    code, err = _main("demo", "--data", str(tmp_path), "--drive", "2030_01_01_drive_0001_sync",
                      "--frames", str(10**12), "--out", str(out), capsys=capsys)  # fmt: skip
    assert code == 2 and "frames: must be >= 2 and <= 100000" in err, err
    assert not out.exists()


def test_demo_dpi_bound_is_plot_dpi_bound() -> None:
    from sibcl_fg.cli import PLOT_MAX_DPI
    from sibcl_fg.demo import DEMO_DPI_RANGE

    assert DEMO_DPI_RANGE[1] == PLOT_MAX_DPI  # a demo's plots can be redrawn at its dpi


# --------------------------------------------------------------------------- evaluate
@pytest.mark.parametrize("option", ["--init-lateral", "--init-longitudinal"])
def test_evaluate_refuses_a_huge_prior_box(tmp_path: Path, option: str) -> None:
    split = tmp_path / "split.txt"
    split.write_text("2030_01_01/2030_01_01_drive_0001_sync/0000000000.png\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["evaluate", "--data", str(tmp_path), "--split", str(split),
                                   "--out", str(out), option, "1e12"])  # fmt: skip
    text = " ".join(res.output.replace("│", " ").split())
    assert res.exit_code == 2 and f"{option}: must be <= 1000, got 1000000000000.0" in text, text
    assert not out.exists()
